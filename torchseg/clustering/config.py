"""The rigidity clustering stage's tunables (``ClusteringConfig``)."""

from __future__ import annotations

from dataclasses import dataclass

from ..errors import check_number


@dataclass(frozen=True)
class ClusteringConfig:
    """Tunables of the rigidity clustering stage."""

    threshold_sigmas: float = 4.0
    """a pair is non-rigid once its distances vary more than noise would at this many sigma (chi-square, all frames)"""
    floor_m: float = 0.002
    """change (m) between two frames that flags a pair of noise-free points: covers what the noise model misses"""
    chunk_bytes: int = 256 * 2**20
    """memory budget (bytes) of the (frames, N, N) pair intermediates of one chunk of frames"""

    def __post_init__(self):
        check_number("clustering.threshold_sigmas", self.threshold_sigmas, above=0)
        check_number("clustering.floor_m", self.floor_m, above=0)
        check_number("clustering.chunk_bytes", self.chunk_bytes, integer=True, minimum=1)

    @property
    def floor_variance(self) -> float:
        """The variance (m^2) added to every distance for what the noise model misses."""
        return self.floor_m**2 / (2 * self.threshold_sigmas**2)
