"""Column batching of the monitor: rows per series group in, Rerun-ready :class:`ColumnBlock` columns out.

Each accepted frame becomes one row in the buffer of its series group (several entities that share a
time index); the rows of a record batch taken at once go in as one array, built from its columns (the
change-only series from where the column changes). A group is turned into numpy columns when it holds
``block_rows`` rows (a block is cut there, however its rows came), when
``flush_interval_ns`` has passed since the last time flush (so nothing waits longer than that), or on
:meth:`MonitorCore.close`.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from enum import StrEnum
from typing import Any

import numpy as np

__all__ = [
    "SLOW_FLUSHES",
    "BlockKind",
    "ColumnBatcher",
    "ColumnBlock",
    "SeriesGroup",
    "stack_columns",
]


class BlockKind(StrEnum):
    """What a :class:`ColumnBlock` holds."""

    SCALARS = "scalars"
    TEXT = "text"


@dataclass(frozen=True, slots=True, eq=False)
class ColumnBlock:
    """One block of rows of one entity, ready for ``rr.send_columns``.

    Attributes
    ----------
    entity
        Rerun entity path, e.g. ``"axis_A/feedback/position_m"``.
    kind
        :class:`BlockKind`.
    sample
        ``(rows,)`` int64 sample index k of every row.
    values
        ``(rows,)`` float64 for scalars, ``(rows, width)`` for a vector series (one entity whose rows
        hold ``width`` scalars, each a series of its own: the control points); ``(rows,)`` object array
        of ``str`` for text.
    cycle
        ``(rows,)`` int64 trajectory cycle of every row, or ``None`` for series without a cycle timeline.
    levels
        ``(rows,)`` object array of log levels (``"INFO"``, ``"WARN"``) for text, else ``None``.
    names
        The name of each column of a vector block whose columns are named by what arrived (a service's
        counters and figures), else ``None``.
    """

    entity: str
    kind: BlockKind
    sample: np.ndarray
    values: np.ndarray
    cycle: np.ndarray | None = None
    levels: np.ndarray | None = None
    names: tuple[str, ...] | None = None

    @property
    def rows(self) -> int:
        """Number of rows in the block."""
        return int(self.sample.shape[0])


class SeriesGroup:
    """Row buffer of entities that share one time index; full buffers go to the batcher's ready list.

    Rows of a scalar group are ``(sample, [cycle,] value_0, value_1, ...)``, one value per entity; rows of
    a text group are ``(sample, text, level)``. A *vector* group has one entity and every value of a row
    goes to it (``(rows, width)`` values: one series per column). A scalar group also takes rows a block
    at a time (:meth:`extend`: an ``(n, width)`` float64 array of such rows, from a record batch's
    columns); rows keep their order either way and a block is cut at ``block_rows`` rows as it is row by
    row.
    """

    __slots__ = (
        "_batcher",
        "_chunk_rows",
        "chunks",
        "cycle",
        "entities",
        "kind",
        "limit",
        "names",
        "rows",
        "slow",
        "vector",
    )

    def __init__(
        self,
        batcher: ColumnBatcher,
        entities: tuple[str, ...],
        cycle: bool,
        kind: BlockKind,
        slow: bool = False,
        vector: bool = False,
        names: tuple[str, ...] | None = None,
    ) -> None:
        self._batcher = batcher
        self.entities = entities
        self.cycle = cycle
        self.kind = kind
        self.slow = slow
        self.vector = vector
        self.names = names
        self.rows: list[tuple[Any, ...]] = []
        self.chunks: list[np.ndarray] = []  # held before ``rows``, in order
        self._chunk_rows = 0
        self.limit = batcher.block_rows  # rows the list may reach before the group is a block

    @property
    def held(self) -> int:
        """Rows held (appended and extended), not yet emitted."""
        return len(self.rows) + self._chunk_rows

    def append(self, row: tuple[Any, ...]) -> None:
        """Add one row; a full group is turned into blocks at once."""
        rows = self.rows
        rows.append(row)
        if len(rows) >= self.limit:
            self._batcher._emit(self)

    def extend(self, table: np.ndarray) -> None:
        """Add the rows of ``table`` (``(n, width)`` float64, laid out as :meth:`append` rows)."""
        block_rows = self._batcher.block_rows
        while len(table):
            if self.rows:  # rows appended earlier go first
                self.chunks.append(np.array(self.rows, dtype=np.float64))
                self._chunk_rows += len(self.rows)
                self.rows = []
            part, table = table[: block_rows - self._chunk_rows], table[block_rows - self._chunk_rows :]
            self.chunks.append(part)
            self._chunk_rows += len(part)
            if self._chunk_rows >= block_rows:
                self._batcher._emit(self)
        self.limit = block_rows - self._chunk_rows

    def take(self) -> list[ColumnBlock]:
        """The held rows as one block per entity (empties the group)."""
        rows, self.rows = self.rows, []
        chunks, self.chunks = self.chunks, []
        self._chunk_rows = 0
        self.limit = self._batcher.block_rows
        if self.kind is BlockKind.TEXT:
            sample = np.fromiter((r[0] for r in rows), dtype=np.int64, count=len(rows))
            text = np.array([r[1] for r in rows], dtype=object)
            levels = np.array([r[2] for r in rows], dtype=object)
            return [ColumnBlock(self.entities[0], BlockKind.TEXT, sample, text, levels=levels)]
        if chunks:
            if rows:
                chunks.append(np.array(rows, dtype=np.float64))
            table = chunks[0] if len(chunks) == 1 else np.concatenate(chunks)
        else:
            table = np.array(rows, dtype=np.float64)
        sample = table[:, 0].astype(np.int64)
        first = 1
        cycle = None
        if self.cycle:
            cycle = table[:, 1].astype(np.int64)
            first = 2
        if self.vector:
            values = np.ascontiguousarray(table[:, first:])
            return [ColumnBlock(self.entities[0], BlockKind.SCALARS, sample, values, cycle, names=self.names)]
        return [
            ColumnBlock(entity, BlockKind.SCALARS, sample, np.ascontiguousarray(table[:, first + i]), cycle)
            for i, entity in enumerate(self.entities)
        ]


def stack_columns(*columns: Any) -> np.ndarray:
    """Equal-length columns as the ``(n, len(columns))`` float64 rows :meth:`SeriesGroup.extend` takes."""
    out = np.empty((len(columns[0]), len(columns)))
    for i, column in enumerate(columns):
        out[:, i] = column
    return out


#: A slow group is flushed by time every this many flush intervals (3 s at the default 0.75 s).
SLOW_FLUSHES = 4


class ColumnBatcher:
    """Collects rows per series group and hands them out as :class:`ColumnBlock` columns.

    Parameters
    ----------
    block_rows
        A group becomes blocks as soon as it holds this many rows (default 2,048); :meth:`poll` hands
        them out.
    flush_interval_ns
        :meth:`poll` also emits every non-empty group when this long has passed since its last time
        flush (default 0.75 s), so no row waits longer than that before it reaches the sink; a *slow*
        group (a few rows a second, e.g. health counters) only every :data:`SLOW_FLUSHES` of those.
        Rerun's cost is per ``send_columns`` call: ~120 health series flushed at 2 Hz with a row or
        two each were most of the monitor's Rerun work.
    """

    def __init__(self, block_rows: int = 2048, flush_interval_ns: int = 750_000_000) -> None:
        if isinstance(block_rows, bool) or not isinstance(block_rows, int) or block_rows < 1:
            raise ValueError(f"block_rows must be an integer >= 1, got {block_rows!r}")
        if (
            isinstance(flush_interval_ns, bool)
            or not isinstance(flush_interval_ns, int)
            or flush_interval_ns < 1
        ):
            raise ValueError(f"flush_interval_ns must be an integer >= 1, got {flush_interval_ns!r}")
        self.block_rows = block_rows
        self.flush_interval_ns = flush_interval_ns
        self._groups: dict[str, SeriesGroup] = {}
        self._ready: list[ColumnBlock] = []
        self._next_flush_ns: int | None = None
        self._flushes = 0
        self.rows_out = 0

    def group(
        self,
        name: str,
        entities: Sequence[str],
        *,
        cycle: bool = False,
        kind: BlockKind = BlockKind.SCALARS,
        slow: bool = False,
        vector: bool = False,
        names: tuple[str, ...] | None = None,
    ) -> SeriesGroup:
        """Declare (once) a group of entities sharing a time index; returns it (the same one again).

        ``slow``: flushed by time only every :data:`SLOW_FLUSHES` intervals (still at once when full).
        ``vector``: one entity whose rows are vectors (see :class:`SeriesGroup`), ``names`` its columns'.
        """
        existing = self._groups.get(name)
        entities = tuple(entities)
        if existing is not None:
            if existing.entities != entities or existing.cycle != cycle or existing.kind is not kind:
                raise ValueError(f"group {name!r} is already declared with other entities or options")
            return existing
        if not entities:
            raise ValueError(f"group {name!r}: entities must not be empty")
        if (kind is BlockKind.TEXT or vector) and len(entities) != 1:
            raise ValueError(f"group {name!r}: a text or vector group has one entity, got {len(entities)}")
        if names is not None and not vector:
            raise ValueError(f"group {name!r}: only a vector group names its columns")
        group = self._groups[name] = SeriesGroup(self, entities, cycle, kind, slow, vector, names)
        return group

    def append(self, name: str, row: tuple[Any, ...]) -> None:
        """Add one row to the declared group ``name`` (see :class:`SeriesGroup`)."""
        self._groups[name].append(row)

    def _emit(self, group: SeriesGroup) -> None:
        self.rows_out += group.held
        self._ready.extend(group.take())

    def poll(self, t_ns: int) -> list[ColumnBlock]:
        """Blocks of full groups, plus every non-empty group once ``flush_interval_ns`` has passed."""
        next_flush = self._next_flush_ns
        if next_flush is None:
            self._next_flush_ns = t_ns + self.flush_interval_ns
        elif t_ns >= next_flush:
            self._next_flush_ns = t_ns + self.flush_interval_ns
            self._flushes += 1
            if self._flushes % SLOW_FLUSHES == 0:
                return self.drain()
            for group in self._groups.values():
                if group.held and not group.slow:
                    self._emit(group)
        if not self._ready:
            return []
        ready, self._ready = self._ready, []
        return ready

    def drain(self) -> list[ColumnBlock]:
        """Every row held, as blocks, now."""
        for group in self._groups.values():
            if group.held:
                self._emit(group)
        ready, self._ready = self._ready, []
        return ready

    @property
    def rows_in(self) -> int:
        """Rows appended so far."""
        return self.rows_out + self.pending_rows

    @property
    def pending_rows(self) -> int:
        """Rows held and not yet emitted (blocks ready but not yet handed out count as emitted)."""
        return sum(g.held for g in self._groups.values())
