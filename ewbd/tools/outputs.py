"""The output options the offline tools share (``--json``, ``--plot``, ``--write`` with ``--force``):
their argparse lines, and the one rule for a ``--write`` file: an existing file is refused
without ``--force``, and any failure to write it is one LogPathError naming the option."""
from __future__ import annotations

import argparse
from pathlib import Path

from ewbd.errors import LogPathError

#: each output option's argparse settings (the help text is the command's own)
_OPTIONS: dict[str, dict] = {
    "json": {"action": "store_true"},
    "plot": {"metavar": "FILE.png"},
    "write": {"metavar": "FILE.yaml"},
}
FORCE_HELP = "let --write overwrite an existing file"


def add_output_arguments(parser: argparse.ArgumentParser, **helps: str | None) -> None:
    """Add ``--NAME`` for each keyword (json, plot, write), in the order given, with its help text
    (None: no help); ``--write`` brings ``--force`` right after it. The order is the command's
    ``--help`` order, which each command keeps as it was."""
    for name, help_text in helps.items():
        parser.add_argument(f"--{name}", help=help_text, **_OPTIONS[name])
        if name == "write":
            parser.add_argument("--force", action="store_true", help=FORCE_HELP)


def refuse_existing(path: str | Path, force: bool) -> None:
    """The --write guard: an existing file is not overwritten unless --force is given."""
    if Path(path).exists() and not force:
        raise LogPathError(f"--write {path}: exists (give --force to overwrite)")


def check_write_path(path: str | Path, force: bool) -> None:
    """Refuse a --write path before anything is read: an existing file, a missing directory."""
    refuse_existing(path, force)
    p = Path(path)
    if not (p.parent if str(p.parent) else Path(".")).is_dir():
        raise LogPathError(f"--write {path}: directory {p.parent} does not exist")


def write_text(path: str | Path, text: str, force: bool) -> None:
    """Write the --write file (the guard again: it may have appeared while the tool worked)."""
    refuse_existing(path, force)
    try:
        Path(path).write_text(text)
    except OSError as exc:
        raise LogPathError(f"--write {path}: cannot write ({exc.strerror or exc})") from None
