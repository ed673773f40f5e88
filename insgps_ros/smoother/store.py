"""Recording of the forward filter's epochs for the smoother, spilled to disk beyond a buffer.

:class:`EpochStore` takes every :class:`~insgps_ros.graph.outputs.EpochRecord`
of the forward pass (alignment and every accepted update), packs it as a
:func:`~insgps_ros.smoother.layout.record_dtype` row, numbers its segment
(a new one where the filter's state stops following from the previous epoch),
keeps up to :data:`MAX_IN_MEMORY` epochs in memory and appends the rest to a
file in a temporary directory, read back through ``np.memmap``
(:mod:`insgps_ros.smoother`, "Memory").
"""

from __future__ import annotations

import math
import shutil
import tempfile
import weakref
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from insgps_ros.graph.ins import STAMP_TOLERANCE
from insgps_ros.graph.outputs import EpochRecord
from insgps_ros.nav.error_model import N_INS_STATES
from insgps_ros.smoother.layout import Tri, has_scale_states, record_dtype, scale_states, smoothed_dtype

__all__ = ["MAX_IN_MEMORY", "EpochStore"]

#: Epochs kept in memory before the store spills to disk.
MAX_IN_MEMORY = 600
_TOL = STAMP_TOLERANCE


class EpochStore:
    """The forward pass's epochs, compact, spilled to disk beyond ``max_in_memory``.

    Callable with an :class:`~insgps_ros.graph.outputs.EpochRecord`: set it (or a
    function calling it) as
    :attr:`~insgps_ros.graph.fusion.FusionComponent.recorder`. Use as a context
    manager, or call :meth:`close`, to remove the temporary files.

    Parameters
    ----------
    workdir : str or Path, optional
        Where the temporary directory goes (default: the system's).
    max_in_memory : int, optional
        Epochs buffered in memory before they are appended to the file
        (default :data:`MAX_IN_MEMORY`).
    segment : callable, optional
        Returns a key that changes when the forward filter's state stops
        following from its previous epoch (position re-initialisation,
        restart); a change (or a stamp going back) starts a new segment,
        smoothed on its own.
    """

    def __init__(
        self,
        workdir: str | Path | None = None,
        max_in_memory: int | None = None,
        segment: Callable[[], Any] | None = None,
    ) -> None:
        self.workdir = None if workdir is None else Path(workdir)
        self.max_in_memory = max(1, int(MAX_IN_MEMORY if max_in_memory is None else max_in_memory))
        self.n: int | None = None
        self.n_gm = 0
        self._segment_key = segment
        self._key: Any = None
        self._segment = -1
        self._last_t = -math.inf
        self._buf: NDArray | None = None
        self._fill = 0
        self._count = 0
        self._dir: Path | None = None
        self._file: Any = None
        self._tri: Tri | None = None
        self._records: NDArray | None = None
        self._cleanup: weakref.finalize | None = None

    # -- writing

    def __call__(self, rec: EpochRecord) -> None:
        """Append one epoch."""
        if self._records is not None:
            raise RuntimeError("EpochStore: records() was called; the store is closed for appending")
        n = len(rec.x_plus)
        n_gm = int(getattr(rec, "n_gm", 0))
        if self.n is None:
            self.n = n
            self.n_gm = n_gm
            self._tri = Tri(n)
            self._buf = np.zeros(self.max_in_memory, record_dtype(n, n_gm))
        elif n != self.n:
            raise ValueError(f"EpochStore: epoch with {n} states after epochs with {self.n}")
        assert self._buf is not None and self._tri is not None
        key = self._segment_key() if self._segment_key is not None else None
        if self._count == 0 or key != self._key or rec.t < self._last_t - _TOL:
            self._segment += 1
        self._key, self._last_t = key, rec.t
        row = self._buf[self._fill]
        row["t"] = rec.t
        row["segment"] = self._segment
        row["r"], row["v"], row["C"] = rec.nav.r_e, rec.nav.v_e, rec.nav.C_b_e
        row["b_a"], row["b_g"] = rec.b_a, rec.b_g
        if has_scale_states(n - n_gm):
            row["s_a"] = np.zeros(3) if rec.s_a is None else rec.s_a
            row["s_g"] = np.zeros(3) if rec.s_g is None else rec.s_g
        if scale_states(n - n_gm) == 12:
            row["m_g"] = np.zeros(6) if rec.m_g is None else rec.m_g
        row["x_minus"], row["x_plus"] = rec.x_minus, rec.x_plus
        row["P_minus"], row["P_plus"] = self._tri.pack(rec.P_minus), self._tri.pack(rec.P_plus)
        row["Phi"] = rec.Phi
        self._fill += 1
        self._count += 1
        if self._fill == len(self._buf):
            self._spill()

    def _spill(self) -> None:
        assert self._buf is not None
        if self._file is None:
            self._dir = Path(tempfile.mkdtemp(prefix=".insgps_smooth_", dir=self.workdir))
            # Removed by close(), or when the store is collected (an exception ended the replay).
            self._cleanup = weakref.finalize(self, shutil.rmtree, self._dir, True)
            self._file = (self._dir / "epochs.bin").open("ab")
        self._buf[: self._fill].tofile(self._file)
        self._fill = 0

    def __len__(self) -> int:
        return self._count

    @property
    def spilled(self) -> bool:
        """True if the epochs went to disk."""
        return self._dir is not None

    # -- reading

    def records(self) -> NDArray:
        """All epochs in order (a read-only memmap once spilled); no more appending after this."""
        if self._records is not None:
            return self._records
        if self._count == 0 or self.n is None:
            self._records = np.zeros(0, record_dtype(N_INS_STATES))
        elif self._file is None:
            assert self._buf is not None
            self._records = self._buf[: self._fill]
        else:
            if self._fill:
                self._spill()
            self._file.close()
            assert self._dir is not None
            self._records = np.memmap(
                self._dir / "epochs.bin", record_dtype(self.n, self.n_gm), mode="r", shape=(self._count,)
            )
        return self._records

    def allocate_smoothed(self) -> NDArray:
        """Array for the backward pass's results (a memmap next to the records once spilled)."""
        n = self.n or N_INS_STATES
        if self._dir is None:
            return np.zeros(self._count, smoothed_dtype(n))
        return np.lib.format.open_memmap(
            self._dir / "smoothed.npy", mode="w+", dtype=smoothed_dtype(n), shape=(self._count,)
        )

    def close(self) -> None:
        """Remove the temporary files. Idempotent."""
        if self._file is not None and not self._file.closed:
            self._file.close()
        self._records = None
        self._buf = None
        if self._cleanup is not None:
            self._cleanup()  # rmtree, once
        self._dir = None

    def __enter__(self) -> EpochStore:
        return self

    def __exit__(self, *exc: object) -> bool:
        self.close()
        return False
