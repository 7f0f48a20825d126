"""The error a filter run raises when a covariance loses positive definiteness."""

from __future__ import annotations

import torch

__all__ = ["FilterDivergenceError"]


class FilterDivergenceError(torch.linalg.LinAlgError):
    """A covariance that must be positive definite is not, at some step of a run.

    A :class:`torch.linalg.LinAlgError` (code that caught that keeps working) whose
    message names the matrix, the sequences of the batch where it failed, and — once
    the unroll and the filter have added them — the step t and the sensor being
    updated, with the likely cause (overflow to inf/NaN, or round-off).

    Attributes:
        matrix: which matrix failed, e.g. "the innovation covariance S".
        sequences: the batch indices where it failed.
        batch: the batch size B.
        nonfinite: whether the failed matrices hold inf or NaN.
        step: the time step t (0..T−1), once known.
        sensor: the sensor whose update failed, once known.
    """

    def __init__(
        self,
        matrix: str,
        sequences: list[int],
        batch: int,
        nonfinite: bool,
        step: int | None = None,
        sensor: str | None = None,
    ) -> None:
        self.matrix, self.sequences, self.batch = matrix, sequences, batch
        self.nonfinite, self.step, self.sensor = nonfinite, step, sensor
        super().__init__(self._message())

    def at(self, *, step: int | None = None, sensor: str | None = None) -> FilterDivergenceError:
        """The same error with the step and/or sensor filled in (those already set stay)."""
        return FilterDivergenceError(
            self.matrix,
            self.sequences,
            self.batch,
            self.nonfinite,
            self.step if self.step is not None else step,
            self.sensor if self.sensor is not None else sensor,
        )

    def _message(self) -> str:
        shown = self.sequences[:10]
        more = f" and {len(self.sequences) - 10} more" if len(self.sequences) > 10 else ""
        where = f"{self.matrix} is not positive definite"
        if self.step is not None:
            where += f" at step {self.step}"
        if self.sensor is not None:
            where += f" in the update of sensor {self.sensor!r}"
        where += f", in sequence(s) {shown}{more} of the batch (B = {self.batch})"
        if self.nonfinite:
            cause = (
                "it holds inf/NaN: the state or covariance overflowed. Likely causes: a "
                "motion model that diverges (a huge Jacobian F: check dt, the controls "
                "and the state's units), or a noise parameter driven to an extreme value"
            )
        else:
            cause = (
                "it is finite but indefinite. Likely causes: round-off (float32, or "
                "covariances spanning many orders of magnitude: try float64), or a "
                "noise covariance far too small for the state's scale"
            )
        return f"{where}; {cause}."
