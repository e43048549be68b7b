"""F108: an episode file that is a symbolic link to a file outside the input folder."""

import os
import shutil


def inject(folder, episode):
    outside = folder.parent / "elsewhere"
    outside.mkdir()
    target = outside / episode.name
    shutil.move(episode, target)
    os.symlink(target, episode)
    return [{"code": "F108", "key": None, "frames": None}]
