"""The campaign's progress on stderr: a tqdm bar on a terminal (case n/N, the current step, ETA
from the profiles' lengths), plain lines otherwise (one when a case starts, one when it ends).

The rule: progress is only told, never asked: nothing here changes what runs or what is judged.
"""
from __future__ import annotations

import sys
from typing import TextIO

from ewbd.campaign.cases import Progress


class PlainProgress(Progress):
    """One line per case start and end (CI logs, a redirected stderr)."""

    def __init__(self, total_cases: int, total_s: float, stream: TextIO = sys.stderr):
        self.total, self.stream = total_cases, stream
        self.n = 0

    def case_started(self, n: int, key: str, profile: str) -> None:
        self.n = n
        print(f"campaign: case {n}/{self.total} {key} ({profile}) ...", file=self.stream, flush=True)

    def step(self, text: str) -> None:
        pass  # a line per step would flood a CI log

    def case_done(self, key: str, outcome: str, wall_s: float, why: str | None, seconds: float) -> None:
        print(f"campaign: case {self.n}/{self.total} {key}: {outcome} ({wall_s:.1f} s)" + (f": {why}" if why else ""),
              file=self.stream, flush=True)

    def close(self) -> None:
        pass


class BarProgress(PlainProgress):
    """tqdm over the campaign's profile seconds: its ETA is the remaining profiles' length at the pace so far."""

    def __init__(self, total_cases: int, total_s: float, stream: TextIO = sys.stderr):
        from tqdm import tqdm
        super().__init__(total_cases, total_s, stream)
        self.bar = tqdm(total=round(total_s, 1), unit="s", file=stream, dynamic_ncols=True,
                        bar_format="{desc} |{bar}| {percentage:3.0f}% [{elapsed}<{remaining}]")

    def case_started(self, n: int, key: str, profile: str) -> None:
        self.n, self.key = n, key
        self.bar.set_description_str(f"case {n}/{self.total} {key}")

    def step(self, text: str) -> None:
        self.bar.set_description_str(f"case {self.n}/{self.total} {self.key} {text}")

    def case_done(self, key: str, outcome: str, wall_s: float, why: str | None, seconds: float) -> None:
        self.bar.write(f"case {self.n}/{self.total} {key}: {outcome} ({wall_s:.1f} s)" + (f": {why}" if why else ""),
                       file=self.stream)
        self.bar.update(round(seconds, 1))

    def close(self) -> None:
        self.bar.close()


def progress_for(total_cases: int, total_s: float, stream: TextIO = sys.stderr) -> PlainProgress:
    return (BarProgress if stream.isatty() else PlainProgress)(total_cases, total_s, stream)
