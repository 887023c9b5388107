"""Progress of the long CLI jobs (demo, experiment, calibrate, sweep): a tqdm bar with its ETA
on a terminal, and nothing else changed."""

from __future__ import annotations

import re
import sys
from collections.abc import Callable
from typing import Any

_FRACTION = re.compile(r"(\d+)/(\d+) ")


def on_terminal() -> bool:
    return sys.stdout.isatty() and sys.stderr.isatty()


def item_lines(line: str) -> int:
    """One unit per item line (indented by two spaces, as every protocol prints them); a
    header such as "calibration: load steps" or "run 2/3: seed 2" is not an item."""
    return 1 if line.startswith("  ") else 0


def fraction_lines() -> Callable[[str], int]:
    """Units from lines that say "k/N ..." (repeatability's visits, quasi-static's poses)."""
    done = [0]

    def count(line: str) -> int:
        match = _FRACTION.search(line)
        if match is None:
            return 0
        k = int(match.group(1))
        step, done[0] = k - done[0], k
        return max(step, 0)

    return count


class Progress:
    """A ``progress=`` callback: prints each line; on a terminal also a bar of ``total`` units
    (``unit``) with its rate and ETA, advanced by ``count(line)`` units per line (from
    ``initial``: a resumed job's work already done).

    The jobs report through ``progress=`` callbacks that print one line per item (a step, a
    pose, a tenth of the visits). ``Progress`` is such a callback: it prints every line as before
    and, only when both stdout and stderr are terminals and ``--quiet`` was not given, also moves
    a bar on stderr (``tqdm.write`` keeps the lines above it). Piped or redirected output, which
    tests and scripts parse, gets exactly the lines it got before, and no bar."""

    def __init__(
        self,
        total: int,
        *,
        unit: str,
        desc: str,
        quiet: bool = False,
        count: Callable[[str], int] = item_lines,
        bar: bool | None = None,
        initial: int = 0,
    ) -> None:
        self.quiet = quiet
        self.count = count
        self.bar: Any = None
        if not quiet and (on_terminal() if bar is None else bar):
            from tqdm import tqdm

            self.bar = tqdm(
                total=total,
                initial=initial,
                unit=unit,
                desc=desc,
                file=sys.stderr,
                dynamic_ncols=True,
            )

    def __call__(self, line: str) -> None:
        if self.quiet:
            return
        if self.bar is None:
            print(line, flush=True)
            return
        self.bar.write(line, file=sys.stdout)
        units = self.count(line)
        if units:
            self.bar.update(units)

    def note(self, line: str) -> None:
        """A line said even with --quiet (a result, not progress), above the bar if there is one."""
        if self.bar is None:
            print(line, flush=True)
        else:
            self.bar.write(line, file=sys.stdout)

    def ask(self, text: str) -> str:
        """A prompt for the person at the robot (``input``): on a line of its own, with the bar
        cleared while they answer and drawn again below, not typed onto the bar's line."""
        if self.bar is None:
            return input(text)
        from tqdm import tqdm

        with tqdm.external_write_mode(file=sys.stderr):
            return input(text)

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()
            self.bar = None

    def __enter__(self) -> Progress:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
