"""Reader of the native raw layout (``docs/raw-log-format.md``): episode folders of images and JSON.

```
raw_logs/<episode_id>/
  episode.json
  rgb_front/000000.jpg   rgb_left/  rgb_right/  rgb_rear/      (.jpg or .png)
  seg_front/000000.png
  measurements/000000.json
```
A frame is the set of files sharing a stem, taken from the union of stems over
``measurements/`` and the member folders, so no file is dropped: a stem with images but no
measurement becomes a frame with ``measurement=None`` and a problem, and a frame missing an image
that other frames have is reported by :mod:`datakit.ingest.validation`. Images are :class:`ImageRef`
paths, read lazily (validation reads each once). The reader never raises for bad content: it
records problems (per frame, or per episode for a missing/invalid ``episode.json``).
"""

from __future__ import annotations

import os
import re
from pathlib import Path
from typing import Any, Iterator

from datakit.errors import InputNotFoundError
from datakit.formats.base import Detection, ImageRef, RawEpisode, RawFrame
from datakit.limits import DEFAULT_LIMITS, MAX_FRAME, Limits
from datakit.safejson import JSONDecodeProblem, read_json_file
from datakit.schema import EPISODE_FILE, IMAGE_MEMBERS, MEASUREMENTS_DIR

__all__ = ["NativeReader", "outlier_share", "is_native_majority"]

# ASCII digits only: str.isdigit() and re's \d also accept "٣" or "３", which int() turns into a
# frame number that collides with the real one.
_IMAGE_NAME = re.compile(r"^([0-9]{6,})\.(jpg|jpeg|png)$", re.IGNORECASE)
_MEASUREMENT_NAME = re.compile(r"^([0-9]{6,})\.json$")


def outlier_share(folders: int) -> int:
    """How many folders of a root may look like another format and still be outliers of the majority:
    one, or a tenth of the folders, whichever is more (docs/formats.md § Format detection)."""
    return max(1, folders // 10)


def is_native_majority(folders: int, with_meta: int) -> bool:
    """True when the folders lacking ``episode.json`` are few enough to be outliers of native episodes."""
    outliers = folders - with_meta
    return 0 < outliers <= outlier_share(folders) and with_meta > outliers


def _is_episode(path: Path) -> bool:
    return (path / EPISODE_FILE).is_file() or (path / MEASUREMENTS_DIR).is_dir()


def _scan(folder: Path, pattern: re.Pattern[str], rel: str,
          problems: list[str]) -> dict[int, list[str]]:
    """Frame index → file names in ``folder``; a file not named like a frame is an episode problem."""
    found: dict[int, list[str]] = {}
    try:
        entries = sorted(os.scandir(folder), key=lambda e: e.name)
    except OSError as e:
        problems.append(f"{rel}/: cannot be listed ({e.strerror or e})")
        return found
    for entry in entries:
        if entry.name.startswith("."):
            continue  # .DS_Store, editor swap files: not part of the log
        match = pattern.match(entry.name)
        if match is None or not entry.is_file():
            problems.append(f"{rel}/{entry.name}: unexpected entry, expected files named "
                            f"NNNNNN.{'json' if pattern is _MEASUREMENT_NAME else 'jpg|png'}")
            continue
        index = int(match.group(1))
        if index > MAX_FRAME:
            problems.append(f"{rel}/{entry.name}: frame number {match.group(1)[:20]} is beyond the largest "
                            f"frame index {MAX_FRAME}")
            continue
        found.setdefault(index, []).append(entry.name)
    return found


def _read_json(path: Path, rel: str, limits: Limits) -> tuple[Any, str | None]:
    """Parse one JSON file within ``limits``; returns ``(value, None)`` or ``(None, problem)``."""
    try:
        return read_json_file(path, rel, limits), None
    except FileNotFoundError:
        return None, f"{rel}: missing file"
    except OSError as e:
        return None, f"{rel}: cannot be read ({e.strerror or e})"
    except JSONDecodeProblem as e:
        return None, str(e)


class NativeReader:
    """The native layout: ``<root>/<episode_id>/{episode.json, measurements/, rgb_*/, seg_front/}``.

    ``root`` is either a folder of episode folders or one episode folder. An episode folder is one
    holding ``episode.json`` or ``measurements/``.
    """

    name = "native"

    def __init__(self, limits: Limits | None = None) -> None:
        self.limits = limits or DEFAULT_LIMITS
        self._counts: dict[Path, tuple[int, int]] = {}   # root → (episode folders, those holding episode.json)

    def folder_counts(self, root: Path) -> tuple[int, int]:
        """``(episode folders, of which hold episode.json)`` under ``root`` (cached per root)."""
        root = Path(root)
        if root not in self._counts:
            folders = self.list_episodes(root) if root.is_dir() and not _is_episode(root) else []
            self._counts[root] = (len(folders), sum(1 for ep in folders if (root / ep / EPISODE_FILE).is_file()))
        return self._counts[root]

    def detect(self, root: Path) -> Detection:
        """Recognise a native-layout root (one episode folder or a folder of them)."""
        root = Path(root)
        if not root.is_dir():
            return Detection(self.name, False, f"{root} is not a folder")
        if _is_episode(root):
            return Detection(self.name, True, f"{root} is an episode folder ({EPISODE_FILE} or {MEASUREMENTS_DIR}/)")
        n = len(self.list_episodes(root))
        if n:
            return Detection(self.name, True,
                             f"{root} holds {n} episode folder(s) with {EPISODE_FILE} or {MEASUREMENTS_DIR}/")
        return Detection(self.name, False, f"no {EPISODE_FILE} or {MEASUREMENTS_DIR}/ in {root} or its subfolders")

    def list_episodes(self, root: Path) -> list[str]:
        """Episode ids under ``root``, sorted (``[root.name]`` when root is an episode folder)."""
        root = Path(root)
        if _is_episode(root):
            return [root.name]
        if not root.is_dir():
            return []
        return sorted(p.name for p in root.iterdir() if p.is_dir() and not p.name.startswith(".") and _is_episode(p))

    def _folder(self, root: Path, episode: str) -> Path:
        root = Path(root)
        if root.name == episode and _is_episode(root):
            return root
        folder = root / episode
        if not folder.is_dir():
            raise InputNotFoundError(f"{folder}: episode folder not found (episodes in {root}: "
                                     f"{', '.join(self.list_episodes(root)) or 'none'})")
        return folder

    def read_episode(self, root: Path, episode: str) -> RawEpisode:
        """Read one episode: its metadata, and one :class:`RawFrame` per frame stem.

        Args:
            root: the root given to :meth:`list_episodes`.
            episode: one of its episode ids.

        Returns:
            A :class:`RawEpisode` with ``source`` = the folder, frames sorted by index.
            ``problems`` (episode level, quarantines the whole episode) holds a missing or
            invalid ``episode.json``, a missing ``measurements/`` folder and files not named like
            frames; ``missing`` lists member folders the episode does not have. Each frame's
            ``source`` is ``<episode>/measurements/<NNNNNN>.json``, its ``measurement`` the parsed
            JSON (None, with a problem naming the file, when missing or unparseable) and its
            ``images`` the member → lazy :class:`ImageRef` of the files present.

        Raises:
            InputNotFoundError: the episode folder does not exist.
        """
        folder = self._folder(root, episode)
        problems: list[str] = []

        meta, problem = _read_json(folder / EPISODE_FILE, f"{episode}/{EPISODE_FILE}", self.limits)
        if problem is not None:
            if not (folder / EPISODE_FILE).exists():
                problem = f"{episode}/{EPISODE_FILE}: missing (every episode folder needs one)"
                folders, others = self.folder_counts(root)
                if is_native_majority(folders, others) and (folder / MEASUREMENTS_DIR).is_dir():
                    # the other folders outvote this one (how auto-detection chose native, detect.py); no count in
                    # the message: an episode's record depends on its own input only (an append equals a one-shot)
                    problem = (f"{episode}: looks like transfuser among native episodes "
                               f"(measurements/ but no {EPISODE_FILE}); {EPISODE_FILE}: missing, every native "
                               f"episode folder needs one")
            problems.append(problem)
            meta = {}
        elif not isinstance(meta, dict):
            problems.append(f"{episode}/{EPISODE_FILE}: must be a JSON object, got {type(meta).__name__}")
            meta = {}

        measurements: dict[int, list[str]] = {}
        if (folder / MEASUREMENTS_DIR).is_dir():
            measurements = _scan(folder / MEASUREMENTS_DIR, _MEASUREMENT_NAME,
                                 f"{episode}/{MEASUREMENTS_DIR}", problems)
        else:
            problems.append(f"{episode}/{MEASUREMENTS_DIR}/: missing folder (one JSON record per frame)")
        images: dict[str, dict[int, list[str]]] = {}
        missing: list[str] = []
        for member in IMAGE_MEMBERS:
            if (folder / member).is_dir():
                images[member] = _scan(folder / member, _IMAGE_NAME, f"{episode}/{member}", problems)
            else:
                missing.append(member)

        others = sorted(p.name for p in folder.iterdir() if p.is_dir() and not p.name.startswith(".")
                        and p.name not in (MEASUREMENTS_DIR, *IMAGE_MEMBERS))
        if others:  # e.g. seg_left/, depth/: not part of a sample in this version; reported, not dropped silently
            meta = {**meta, "unmapped_sensors": others}
        ep = RawEpisode(episode=episode, meta=meta, source=str(folder), missing=missing, problems=problems)
        stems = set(measurements).union(*images.values())
        dirs = {m: folder / m for m in (MEASUREMENTS_DIR, *images)}   # joined once, not per file
        for index in sorted(stems):
            ep.frames.append(self._frame(dirs, episode, index, measurements.get(index), images))
        return ep

    def _frame(self, dirs: dict[str, Path], episode: str, index: int, names: list[str] | None,
               images: dict[str, dict[int, list[str]]]) -> RawFrame:
        stem = f"{index:06d}"
        source = f"{episode}/{MEASUREMENTS_DIR}/{names[0] if names else stem + '.json'}"
        frame = RawFrame(episode=episode, frame=index, source=source, measurement=None)
        if names is None:
            have = [f"{m}/{files[index][0]}" for m, files in images.items() if index in files]
            frame.problems.append(f"{source}: missing measurement (the frame has {', '.join(have)})")
        else:
            if len(names) > 1:
                frame.problems.append(f"{source}: several measurement files for frame {index}: {', '.join(names)}")
            value, problem = _read_json(dirs[MEASUREMENTS_DIR] / names[0], source, self.limits)
            if problem is not None:
                frame.problems.append(problem)
            else:
                frame.measurement = value  # type checked by validation (may not be an object)
        for member, files in images.items():
            found = files.get(index)
            if not found:
                continue  # validation reports it: it knows which members the episode has
            name = found[0]
            rel = f"{episode}/{member}/{name}"
            if len(found) > 1:
                frame.problems.append(f"{rel}: several {member} images for frame {index}: {', '.join(found)}")
            ext = name.rsplit(".", 1)[1].lower()
            frame.images[member] = ImageRef(ext="jpg" if ext == "jpeg" else ext, path=dirs[member] / name,
                                            source=rel)
        return frame

    def iter_episodes(self, root: Path) -> Iterator[RawEpisode]:
        """Read every episode under ``root`` in sorted order."""
        for episode in self.list_episodes(root):
            yield self.read_episode(root, episode)
