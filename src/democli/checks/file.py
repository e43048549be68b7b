"""F1xx: the episode file itself — readable, non-empty, self-contained, of one length."""

from __future__ import annotations

from democli.checks.base import Hit, framework_rule, rule
from democli.checks.view import LENGTH_GROUPS, EpisodeView


@framework_rule("F101", "file.unreadable", "error")
def unreadable():
    """The episode file cannot be opened: truncated, corrupt, or not HDF5 at all.

    A recording interrupted by a full disk or a killed writer leaves a file that no loader
    can open. Nothing else can be checked in it; clean drops it.
    """


@rule("F102", "file.empty", "error")
def empty(view: EpisodeView):
    """The episode holds no frames (zero-length timestamps and keys, or no datasets at all).

    An empty episode is what a recorder writes when it is started and stopped at once; it
    would crash a training loader that slices windows from it.
    """
    if not view.episode.arrays and not view.episode.blocked:
        yield Hit(None, "the file holds no datasets")
    elif view.frames == 0:
        yield Hit(None, "the episode has 0 frames")


@rule("F103", "file.external", "error")
def external(view: EpisodeView):
    """A dataset lives outside the file: an HDF5 external link, a virtual dataset with sources
    in other files, or external raw storage.

    democli never follows these: a dataset from an outside source must not make it read
    files outside the dataset folder, and a version must hold what it describes.
    Bad: ``f["observations/q"] = h5py.ExternalLink("../other.h5", "/q")``.
    Good: the array stored in the episode file itself.
    """
    for path, blocked in sorted(view.episode.blocked.items()):
        if blocked.reason == "external":
            yield Hit(path, f"{path}: {blocked.message}")


@rule("F104", "file.unequal_length", "error")
def unequal_length(view: EpisodeView):
    """A key's frame count differs from the episode's (the timestamps' length).

    Keys of unequal length mean a stream stopped early or a writer dropped frames from one
    key only; every later frame would pair an observation with the wrong action.
    """
    n = view.frames
    if n is None:
        return
    for path, info in sorted(view.episode.arrays.items()):
        group = path.split("/", 1)[0]
        if group in LENGTH_GROUPS and path.count("/") == 1 and info.frames != n:
            yield Hit(path, f"{path} has {info.frames} frames, the episode has {n}")
    for stream in view.episode.raw_streams():
        data = view.episode.arrays.get(f"raw/{stream}/data")
        ts = view.episode.arrays.get(f"raw/{stream}/timestamps")
        if data is not None and ts is not None and data.frames != ts.frames:
            yield Hit(f"raw/{stream}", f"raw/{stream}/data has {data.frames} samples, its timestamps {ts.frames}")


@rule("F105", "file.read_error", "error")
def read_error(view: EpisodeView):
    """A dataset exists but reading it fails (a corrupt chunk, a decompression error).

    The file opens and lists its keys, so only reading every array finds this; with
    ``--deep`` the image chunks are decompressed frame by frame too. A camera stored as video
    is C101's (decoded once there).
    """
    for path in sorted(view.episode.arrays):
        if view.episode.arrays[path].compression == "video":
            continue  # a video-backed camera's decoding is C101's (one pass, in checks/cameras.py)
        if view.is_image(path):
            if view.deep and path not in view.read_errors:
                try:
                    for _ in view.episode.iter_frames(path):
                        pass
                except MemoryError:
                    raise
                except Exception as exc:
                    view.read_errors[path] = f"{type(exc).__name__}: {exc}"
        else:
            view.read(path)
    for path, error in sorted(view.read_errors.items()):
        yield Hit(path, f"cannot read {path}: {error}")


@framework_rule("F106", "file.worker_failure", "error")
def worker_failure():
    """Reading the episode crashed its worker or ran past the memory or time limit.

    Untrusted files are parsed in worker processes under limits (``--max-memory-mb``,
    ``--timeout``); a file that crashes or exhausts the HDF5 library becomes this finding
    and the run goes on.

    Bad: an episode file whose HDF5 structure sends the library into a loop; the worker is
    killed at ``--timeout`` seconds: ``F106 reading episode_000004.h5 failed: exceeded 600 s (timeout)``.
    Good: the same episode re-recorded or repaired opens within the limits and is checked.
    """


@rule("F107", "file.filter_unavailable", "error")
def filter_unavailable(view: EpisodeView):
    """A dataset needs an HDF5 compression filter that is not built in.

    Dynamically loaded filter plugins are code; democli never loads them. Store episodes
    with gzip, lzf or no compression, or decompress them before validating.
    """
    for path, blocked in sorted(view.episode.blocked.items()):
        if blocked.reason == "filter":
            yield Hit(path, f"{path}: {blocked.message}")


@framework_rule("F108", "file.link_outside", "error")
def link_outside():
    """An episode file is a symbolic link to a file outside the input folder.

    Not followed unless ``--follow-symlinks`` is given (for DVC, git-annex or NAS layouts
    that link into a store you trust).

    Bad: ``raw/episode_000004.h5 -> /mnt/store/episode_000004.h5`` (left out, reported).
    Good: the file itself in the folder, or ``--follow-symlinks`` for a store you trust.
    """


@rule("F109", "file.chunk_too_large", "error")
def chunk_too_large(view: EpisodeView):
    """A compressed dataset's chunks would each decompress to over 256 MiB: a chunk bomb.

    HDF5 decompresses a whole chunk to read any element of it, so a few KB of gzip'd zeros
    can declare a chunk of gigabytes (a "chunk bomb"), and a careless writer that stores a
    whole episode as one chunk makes every frame read cost the whole episode. A compressed
    chunk over ``MAX_CHUNK_BYTES`` (256 MiB, over 20 times a 1080p RGB frame) is refused
    from its declared chunk shape and dtype, before anything is read.
    Bad: ``create_dataset("q", shape=(T, 7), chunks=(T, 7), compression="gzip")`` for a huge T.
    Good: one frame, or a few, per chunk; rechunk with ``h5repack -l KEY:CHUNK=1x480x640x3``.
    """
    for path, blocked in sorted(view.episode.blocked.items()):
        if blocked.reason == "chunk":
            yield Hit(
                path,
                f"{path}: {blocked.message}; rechunk it to a frame or a few per chunk: "
                f"h5repack -l {path}:CHUNK=DIMxDIM... IN.h5 OUT.h5",
            )
