"""The --plot plumbing every command shares: which files matplotlib can write, the path
check made before anything is read, and saving a figure (one error, the figure closed; the
time-series figures also end the same way: grid, title, save)."""
from __future__ import annotations

from pathlib import Path

from ewbd.errors import LogPathError


def plot_formats() -> list[str]:
    """The file extensions --plot can write (matplotlib's)."""
    from matplotlib.backend_bases import FigureCanvasBase
    return sorted(FigureCanvasBase.get_supported_filetypes())


def check_plot_path(path: str | Path) -> None:
    """Refuse a --plot path before anything is read or written: extension, directory."""
    p = Path(path)
    ext = p.suffix.lower().lstrip(".")
    formats = plot_formats()
    if ext not in formats:
        raise LogPathError(f"plot file {path}: unknown extension '{p.suffix or '(none)'}' "
                           f"(allowed: {', '.join('.' + f for f in formats)})")
    parent = p.parent if str(p.parent) else Path(".")
    if p.is_dir():
        raise LogPathError(f"plot file {path}: is a directory")
    if not parent.is_dir():
        raise LogPathError(f"plot file {path}: directory {parent} does not exist")


def save_figure(fig, path: str | Path, dpi: int = 110) -> None:
    """Write ``fig`` to ``path`` and close it; an unwritable file is one LogPathError."""
    import matplotlib.pyplot as plt
    try:
        fig.savefig(path, dpi=dpi)
    except OSError as exc:
        raise LogPathError(f"plot file {path}: cannot write ({exc.strerror or exc})") from None
    finally:
        plt.close(fig)


def finish_figure(fig, axes, path: str | Path, title: str | None = None) -> None:
    """The time-series figures' common end: a light grid on every axis, the title, saved."""
    for a in axes:
        a.grid(True, alpha=0.3)
    if title is not None:
        fig.suptitle(title)
    save_figure(fig, path)
