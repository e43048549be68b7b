"""democli.loader.EpisodeDataset on a version folder, with torch 2.13.0 (the robomimic venv has it).

    python interop/check_loader.py SOURCE_VERSION

Every item's windows are compared with the source: observation history and action chunk
values, the padding masks at both ends, normalisation by stats.json, a DataLoader batch.
"""

import json
import sys
from pathlib import Path

import numpy as np


def main(argv):
    import torch

    from democli.exporters.check import SourceEpisodes
    from democli.loader import EpisodeDataset

    version = Path(argv[1])
    src = SourceEpisodes(version)
    raw = EpisodeDataset(version, split="train", chunk=5, history=3, normalize=False)
    norm = EpisodeDataset(version, split="train", chunk=5, history=3, normalize=True)
    stats = json.loads((version / "stats.json").read_text())["features"]
    jp = stats["observations/joint_positions"]
    index = 0
    for ref in raw.refs:
        want = src.frames(ref.id)
        for t in range(want.frames):
            item = raw[index]
            obs = np.clip(np.arange(t - 2, t + 1), 0, want.frames - 1)
            act = np.clip(np.arange(t, t + 5), 0, want.frames - 1)
            if not np.array_equal(item["observation.state"].numpy(), want.state[obs]):
                print(f"FAIL loader: observation.state, episode {ref.id}, frame {t}")
                return 1
            if not np.array_equal(item["action"].numpy(), want.action[act]):
                print(f"FAIL loader: action, episode {ref.id}, frame {t}")
                return 1
            if item["observation_pad"].tolist() != [t - 2 + k < 0 for k in range(3)] or item["action_pad"].tolist() != [
                t + k >= want.frames for k in range(5)
            ]:
                print(f"FAIL loader: padding masks, episode {ref.id}, frame {t}")
                return 1
            index += 1
    got = norm[10]["observation.state"].numpy()[:, :7]
    expect = (raw[10]["observation.state"].numpy()[:, :7] - np.float32(jp["mean"])) / np.float32(jp["std"])
    if not np.allclose(got, expect, atol=1e-5):
        print("FAIL loader: normalisation of observations/joint_positions differs from stats.json")
        return 1
    batch = next(iter(torch.utils.data.DataLoader(norm, batch_size=4, shuffle=True)))
    assert tuple(batch["action"].shape) == (4, 5, src.layout.action_dim)
    print(f"OK loader (torch {torch.__version__}): {index} train windows equal to {version}")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv))
