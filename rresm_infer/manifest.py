"""A batch job's record of the pairs it finished, ``rresm_manifest.jsonl`` in the output folder: what lets a job
stopped at any point resume without losing a pair or writing one twice.

The first line holds the job's settings (every option that changes an output file); each later line one pair whose
files were all written: its stem, its input names and each file's name, size and sha256. A pair counts as complete
only while every file it lists is there with that size and digest, so a file deleted or changed since is made
again. A line is appended after its pair's files are in place, so a stop between the two costs one pair's redo,
never a gap; a last line cut short by a crash is ignored.
"""
from __future__ import annotations

import hashlib
import json
import os
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from .formats import OutputError

MANIFEST_NAME = "rresm_manifest.jsonl"


def sha256_of(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


def _file_matches(path: Path, size: int, digest: str) -> bool:
    try:
        if path.stat().st_size != size:
            return False
        return sha256_of(path.read_bytes()) == digest
    except OSError:
        return False


class Manifest:
    """The manifest of one output folder, opened for a job with ``settings`` (JSON-ready values).

    A manifest written under other settings is refused (an OutputError naming it and the first setting that
    differs): resuming would mix two jobs' outputs in one folder.
    """

    def __init__(self, folder: str | Path, settings: Mapping[str, Any]) -> None:
        self.path = Path(folder) / MANIFEST_NAME
        self.settings = json.loads(json.dumps(dict(settings)))  # as it reads back: tuples as lists
        self.pairs: dict[str, dict] = {}
        self._prefix = json.dumps({"settings": self.settings}) + "\n"  # what the next line needs first
        if os.path.lexists(self.path):
            self._read()

    def _read(self) -> None:
        try:
            text = self.path.read_text(encoding="utf-8")
        except (OSError, UnicodeDecodeError) as e:
            raise OutputError(f"cannot read the job's manifest ({getattr(e, 'strerror', None) or e})",
                              self.path) from None
        lines = text.splitlines()
        # A last line a crash cut short is ended first, so the next one stands on its own.
        self._prefix = "" if text.endswith("\n") else "\n"
        try:
            header = json.loads(lines[0])["settings"]
        except (IndexError, ValueError, KeyError, TypeError):
            raise OutputError("is not an rresm-infer manifest (no settings on its first line); move it away",
                              self.path) from None
        for key in sorted(set(header) | set(self.settings)):
            if header.get(key) != self.settings.get(key):
                raise OutputError(
                    f"was written by a job with other settings ({key}: {header.get(key)!r} there, "
                    f"{self.settings.get(key)!r} now); give the same options to resume, or another -o", self.path)
        for line in lines[1:]:
            try:
                entry = json.loads(line)
                self.pairs[entry["stem"]] = entry
            except (ValueError, KeyError, TypeError):
                continue  # a line cut short by a crash: its pair is done again

    def is_complete(self, stem: str, left: str, right: str) -> bool:
        """Whether the pair ``stem`` of these inputs was written whole and its files are still as written."""
        entry = self.pairs.get(stem)
        if entry is None or entry.get("left") != left or entry.get("right") != right:
            return False
        folder = self.path.parent
        return all(_file_matches(folder / name, f["size"], f["sha256"]) for name, f in entry["files"].items())

    def record(self, stem: str, left: str, right: str, files: Mapping[str, bytes]) -> None:
        """Append the line of a pair whose ``files`` (name -> content) are in place in the folder."""
        entry = {"stem": stem, "left": left, "right": right,
                 "files": {name: {"size": len(data), "sha256": sha256_of(data)} for name, data in files.items()}}
        try:
            with open(self.path, "a", encoding="utf-8") as f:
                f.write(self._prefix + json.dumps(entry) + "\n")
                f.flush()
                os.fsync(f.fileno())
        except OSError as e:
            raise OutputError(f"cannot write the job's manifest ({e.strerror or e})", self.path) from None
        self._prefix = ""
        self.pairs[stem] = entry
