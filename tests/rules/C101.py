"""C101: a real camera video truncated mid-file does not decode: a finding, not a crash."""

from camera_samples import KEY, VIDEO, contract_for, dobot_copy, validate_cameras


def run(tmp_path):
    folder = dobot_copy(tmp_path, (0,))
    contract = contract_for(folder, tmp_path)
    video = folder / VIDEO.format(0)
    data = video.read_bytes()
    video.write_bytes(data[: len(data) * 2 // 3])  # the moov box sits at the end: the index is lost
    report = validate_cameras(folder, contract, deep=False)
    return report, [{"code": "C101", "key": KEY, "frames": None, "episode": "episode_000000"}]
