"""A participant's pages in order (:class:`Layout`) and the per-app cache of them.

A layout never changes once the participant is enrolled, so each server
process keeps the recent ones in memory (:class:`LayoutCache`, owned by the
app: see :class:`study_app.app.AppState`).
"""
from __future__ import annotations

import threading
from collections import OrderedDict
from dataclasses import dataclass

from .constants import LIKERT, PAIRWISE, PRACTICE, RANKING, REPEAT
from . import raw_sql

LAYOUT_CACHE_SIZE = 20000


@dataclass(frozen=True)
class TrialInfo:
    id: int
    idx: int
    kind: str
    attention: bool
    part: int
    number: int
    of: int
    reference: str | None  # image id of the reference face (ranking kinds)
    images: tuple  # image ids at positions 1..n


@dataclass(frozen=True)
class Layout:
    """A participant's pages in order."""

    trials: tuple
    by_id: dict


class LayoutCache:
    """LRU cache of :class:`Layout` by participant id."""

    def __init__(self, size: int = LAYOUT_CACHE_SIZE):
        self.size = size
        self.data: OrderedDict = OrderedDict()
        self.lock = threading.Lock()

    def get(self, conn, participant_id: int) -> Layout:
        with self.lock:
            layout = self.data.get(participant_id)
            if layout is not None:
                self.data.move_to_end(participant_id)
                return layout
        layout = load_layout(conn, participant_id)
        self.put(participant_id, layout)
        return layout

    def put(self, participant_id: int, layout: Layout) -> None:
        with self.lock:
            self.data[participant_id] = layout
            while len(self.data) > self.size:
                self.data.popitem(last=False)

    def clear(self) -> None:
        with self.lock:
            self.data.clear()


_PART_OF_KIND = {PRACTICE: 0, RANKING: 1, REPEAT: 1, LIKERT: 2, PAIRWISE: 1}


def make_layout(rows, items) -> Layout:
    """rows: (id, idx, kind, attention) in idx order; items: trial id -> {position: image id}."""
    parts = [_PART_OF_KIND[r[2]] for r in rows]
    totals = {part: parts.count(part) for part in set(parts)}
    seen = dict.fromkeys(totals, 0)
    out = []
    for (tid, idx, kind, attention), part in zip(rows, parts):
        seen[part] += 1
        its = items.get(tid, {})
        out.append(TrialInfo(tid, idx, kind, bool(attention), part, seen[part], totals[part],
                             its.get(0), tuple(its[k] for k in sorted(its) if k > 0)))
    return Layout(trials=tuple(out), by_id={t.id: t for t in out})


def plan_layout(ids, plan) -> Layout:
    """The layout of a just-enrolled participant: trial row ids and their plan."""
    return make_layout(
        [(tid, i, t.kind, t.attention) for i, (tid, t) in enumerate(zip(ids, plan.trials))],
        {tid: {pos: img.image_id for pos, img in t.items} for tid, t in zip(ids, plan.trials)})


def load_layout(conn, participant_id: int) -> Layout:
    rows = conn.execute(raw_sql.TRIALS, {"p": participant_id}).all()
    items: dict = {}
    for tid, pos, image_id in conn.execute(raw_sql.ITEMS, {"p": participant_id}):
        items.setdefault(tid, {})[pos] = image_id
    return make_layout([tuple(r) for r in rows], items)
