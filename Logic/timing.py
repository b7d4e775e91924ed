"""Per-stage timing and progress reporting through :mod:`logging` (shown with ``-v``)."""

from __future__ import annotations

import contextlib
import logging
import time

log = logging.getLogger("fracture_reduction")


class StageTimer:
    """Wall-clock seconds per named stage: ``with timer.stage("geodesic"): ...``; ``timer.seconds``.

    ``echo``: also tell a user (e.g. ``print``) when each stage starts and how long it took."""

    def __init__(self, echo=None):
        self.seconds: dict[str, float] = {}
        self.echo = echo

    @contextlib.contextmanager
    def stage(self, name: str):
        start = time.perf_counter()
        log.info("%s ...", name)
        if self.echo:
            self.echo(f"{name} ...")
        try:
            yield
        finally:
            elapsed = time.perf_counter() - start
            self.seconds[name] = self.seconds.get(name, 0.0) + elapsed
            log.info("%s: %.2f s", name, elapsed)
            if self.echo:
                self.echo(f"{name}: done in {elapsed:.1f} s")

    @property
    def total(self) -> float:
        return sum(self.seconds.values())


def progress(items, description: str, every: int = 1):
    """Iterate over ``items`` and log ``description k/n`` as it goes."""
    items = list(items)
    for number, item in enumerate(items, start=1):
        yield item
        if number % every == 0 or number == len(items):
            log.info("%s %d/%d", description, number, len(items))
