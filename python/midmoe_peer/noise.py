"""The Rust policy's DDIM starting noise (`models::ddim::GaussianNoise`), bit for bit.

The peer must start each chunk's denoising from the very values the Rust runtime uses, or
its first chunk could not be compared with the runtime's. The Rust generator is SplitMix64
bits turned into N(0, 1) by Box-Muller with a spare: one value pair per two uniforms, the
cosine branch first, the sine branch kept for the next call. The policy thread owns one
stream seeded with the run's seed and `fill`s each chunk's [chunk, 14] buffer from it in
row-major order, so chunk n takes values n*chunk*14 ... (n+1)*chunk*14 - 1 of the stream.

`math.log`, `math.sin` and `math.cos` are the platform's libm, as Rust's `ln` and `sin_cos`
are; values are made in f64 and rounded to f32 once, as Rust's `as f32` does.
"""
from __future__ import annotations

import math

import numpy as np

MASK64 = (1 << 64) - 1
GOLDEN_GAMMA = 0x9E3779B97F4A7C15
MIX1 = 0xBF58476D1CE4E5B9
MIX2 = 0x94D049BB133111EB


class GaussianNoise:
    """A seeded N(0, 1) stream equal to `GaussianNoise::new(seed)`."""

    def __init__(self, seed: int):
        if not 0 <= seed <= MASK64:
            raise ValueError(f"noise seed {seed} is not a u64")
        self.state = seed
        self.spare: float | None = None

    def next_u64(self) -> int:
        self.state = (self.state + GOLDEN_GAMMA) & MASK64
        z = self.state
        z = ((z ^ (z >> 30)) * MIX1) & MASK64
        z = ((z ^ (z >> 27)) * MIX2) & MASK64
        return z ^ (z >> 31)

    def next_open01(self) -> float:
        """Uniform in (0, 1]: never 0, so the log is finite."""
        return ((self.next_u64() >> 11) + 1) * (1.0 / (1 << 53))

    def next_gaussian(self) -> float:
        if self.spare is not None:
            z, self.spare = self.spare, None
            return z
        r = math.sqrt(-2.0 * math.log(self.next_open01()))
        angle = math.tau * self.next_open01()
        self.spare = r * math.sin(angle)
        return r * math.cos(angle)

    def fill(self, n: int) -> np.ndarray:
        """The next `n` values as f32 (what `NoiseSource::fill` writes into a buffer of n)."""
        return np.array([self.next_gaussian() for _ in range(n)], dtype=np.float64).astype(np.float32)
