"""Who drives ahead, behind and alongside whom, per time step and lane: the neighbour columns of exiD and highD.

Rows are (step, lane, position) of every vehicle at every step: ``lane`` an integer whose neighbours are
``lane + 1`` (left) and ``lane - 1`` (right), ``front`` the front bumper's position along the lanes' common
direction of travel and ``length`` the vehicle's. Vehicles of one lane never overlap (SUMO keeps their gaps), so in
a lane, sorted by front, the rears are sorted too, which is what the searches below rely on.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

#: Positions are packed as ``group * _SCALE + front + _SHIFT`` into one sortable float; fronts must lie in
#: (-_SHIFT, _SCALE - _SHIFT) metres.
_SCALE = 16384.0
_SHIFT = 4096.0


@dataclass
class Neighbours:
    """Row index (into the rows given) of each row's neighbour, -1 where there is none."""

    lead: np.ndarray
    rear: np.ndarray
    alongside: np.ndarray


def lane_neighbours(step: np.ndarray, lane: np.ndarray, front: np.ndarray, length: np.ndarray, offset: int) -> Neighbours:
    """Each row's neighbours in lane ``lane + offset`` at the same step.

    ``offset`` 0: the next vehicle ahead and behind in the same lane (``alongside`` is all -1). Otherwise, in the
    adjacent lane: ``alongside`` the first vehicle that overlaps the row's vehicle along the road, ``lead`` the
    nearest vehicle entirely ahead of its front and ``rear`` the nearest entirely behind its rear.
    """
    step = np.asarray(step, dtype=np.int64)
    lane = np.asarray(lane, dtype=np.int64)
    front = np.asarray(front, dtype=np.float64)
    rear_pos = front - np.asarray(length, dtype=np.float64)
    if np.any(np.abs(front) >= _SHIFT):
        raise ValueError(f"lane positions must lie within +-{_SHIFT:.0f} m")
    span = int(lane.max() - lane.min()) + 3 if lane.size else 3
    lane_key = lane - lane.min() + 1 if lane.size else lane
    group = step * span + lane_key
    order = np.lexsort((front, group))
    group_sorted = group[order]
    none = np.full(len(front), -1, dtype=np.int64)
    if offset == 0:
        position = np.empty_like(order)
        position[order] = np.arange(len(order))
        nxt, prv = position + 1, position - 1
        has_next = nxt < len(order)
        has_next[has_next] = group_sorted[nxt[has_next]] == group[has_next]
        has_prev = prv >= 0
        has_prev[has_prev] = group_sorted[prv[has_prev]] == group[has_prev]
        lead, rear = none.copy(), none.copy()
        lead[has_next] = order[nxt[has_next]]
        rear[has_prev] = order[prv[has_prev]]
        return Neighbours(lead, rear, none)
    target = group + int(offset)
    lo = np.searchsorted(group_sorted, target, side="left")
    hi = np.searchsorted(group_sorted, target, side="right")
    packed = group_sorted * _SCALE + front[order] + _SHIFT
    # First vehicle of the target lane whose front is ahead of this rear: alongside if its rear is behind this front.
    first = np.searchsorted(packed, target * _SCALE + rear_pos + _SHIFT, side="right")
    first = np.clip(first, lo, hi)
    in_lane = first < hi
    candidate = order[np.minimum(first, len(order) - 1)]
    is_alongside = in_lane & (rear_pos[candidate] < front)
    alongside = np.where(is_alongside, candidate, -1)
    ahead = first + is_alongside
    lead = np.where(ahead < hi, order[np.minimum(ahead, len(order) - 1)], -1)
    rear = np.where(first - 1 >= lo, order[np.maximum(first - 1, 0)], -1)
    return Neighbours(lead, rear, alongside)
