"""The `--dataset.*` flags of the tools, and writing new dataset copies atomically.

Every tool that writes a dataset goes through `atomic_output_dir`, so that a crash leaves no
half-written output and the input is never touched.
"""

from __future__ import annotations

import contextlib
import json
import logging
import os
import shlex
import shutil
import sys
import tempfile
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path

logger = logging.getLogger(__name__)
STAGING_INFIX = ".tmp-"


@dataclass
class DatasetSource:
    """The `--dataset.*` flags of the lerobot-wcm tools (the same names as lerobot-train's)."""

    # Hub repo id of the dataset (also its name when read from --dataset.root).
    repo_id: str
    # Local dataset root; None reads $HF_LEROBOT_HOME/repo_id or downloads from the Hub.
    root: str | None = None
    revision: str | None = None


def read_record(root: str | Path, rel: str) -> dict | None:
    """A JSON record a tool wrote next to a dataset (e.g. meta/wcm_returns.json), or None."""
    path = Path(root) / rel
    return json.loads(path.read_text()) if path.is_file() else None


def command_line() -> str:
    """The command that is running, as a shell line: what a card shows to reproduce a dataset."""
    return shlex.join([Path(sys.argv[0]).name, *sys.argv[1:]])


def check_output_dir(output_dir: Path, inputs: list[Path] = (), overwrite: bool = False) -> Path:
    """Refuse an output path that exists (unless `overwrite`) or overlaps an input; return it resolved."""
    output_dir = Path(output_dir).expanduser().resolve()
    if output_dir.exists() and not overwrite:
        raise FileExistsError(
            f"Output directory {output_dir} already exists. Choose a new --output_dir: "
            "tools never overwrite a dataset."
        )
    for src in inputs:
        src = Path(src).expanduser().resolve()
        if output_dir.is_relative_to(src) or src.is_relative_to(output_dir):
            raise ValueError(
                f"Output directory {output_dir} overlaps the input dataset at {src}. "
                "Write the new copy somewhere outside the input."
            )
    return output_dir


@contextlib.contextmanager
def atomic_output_dir(output_dir: Path, inputs: list[Path] = (), overwrite: bool = False) -> Iterator[Path]:
    """Yield a fresh temporary directory that becomes `output_dir` only if the block succeeds.

    The temporary directory is a sibling of `output_dir` (same filesystem), so the final
    `os.replace` is atomic. On any error it is removed and `output_dir` never appears. With
    `overwrite`, an existing `output_dir` is replaced only once the new one is complete: it is
    moved into the staging folder, the new one takes its place, and the staging folder is deleted
    (a failure before that leaves the old output as it was).
    """
    output_dir = check_output_dir(output_dir, inputs, overwrite)
    output_dir.parent.mkdir(parents=True, exist_ok=True)
    prefix = f".{output_dir.name}{STAGING_INFIX}"
    # A killed process (SIGKILL, power loss) cannot clean up; say so rather than delete what
    # may be another live writer's staging folder.
    for stale in sorted(output_dir.parent.glob(prefix + "*")):
        logger.warning("%s is the staging folder of an interrupted write of %s; delete it if no tool is running.", stale, output_dir)
    staging = Path(tempfile.mkdtemp(prefix=prefix, dir=output_dir.parent))
    # LeRobot's writers want to create the dataset root themselves.
    work = staging / output_dir.name
    try:
        yield work
        if output_dir.exists():  # only with overwrite (checked above)
            os.replace(output_dir, staging / ".replaced")
        os.replace(work, output_dir)
    finally:
        shutil.rmtree(staging, ignore_errors=True)


def write_modified_copy(
    dataset,
    output_dir: Path,
    repo_id: str,
    add: dict[str, tuple] | None = None,
    remove: list[str] | None = None,
    records: dict[str, dict] | None = None,
    finish: Callable[[Path], None] | None = None,
) -> Path:
    """Write a new copy of `dataset` with columns added/removed, atomically; return its path.

    `add` maps a column to (values in row order, feature info), as LeRobot's `modify_features`
    takes it. Stats are recomputed, the source's own `meta/wcm_*.json` records travel with the copy,
    and `records` (path relative to the root -> JSON object) are written next to them, each with
    the command that made it (for the dataset card).
    `finish(root)` may add files (plots) before the copy appears.
    """
    from lerobot.datasets.dataset_tools import modify_features, recompute_stats

    source = Path(dataset.root)
    with atomic_output_dir(output_dir, [source]) as work:
        new = modify_features(dataset, add_features=add or None, remove_features=remove or None, output_dir=work, repo_id=repo_id)
        recompute_stats(new)
        for extra in sorted((source / "meta").glob("wcm_*.json")):
            shutil.copy2(extra, work / "meta" / extra.name)
        for rel, record in (records or {}).items():
            (work / rel).write_text(json.dumps({**record, "command": command_line()}, indent=2))
        if finish is not None:
            finish(work)
    return Path(output_dir).expanduser().resolve()
