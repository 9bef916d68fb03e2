"""Streaming sessions: a map prepared once, and each agent's rolling window of 10 Hz frames, in this replica.

A car that asks at 10 Hz sends its map once (``POST /v1/sessions``) and then one frame per tick. Each frame is
appended to the session's window of the last ``num_history_steps`` frames; the forecast is of the agents in the
newest frame, each with its rows in the window (an agent left out of a frame is unobserved there, a masked row).
An agent seen in the window but not in the newest frame is still part of the scene, with its rows, as in the
DataModules and ``POST /v1/forecast`` of the same window: context the others are forecast with, not forecast.
The state lives in this process: a load balancer must route every request of a session to the same replica.
"""

from __future__ import annotations

import hashlib
import secrets
import threading
import time
from collections import deque
from dataclasses import dataclass, field

import numpy as np

from datamodules.vocabulary import AgentType
from serve.admission import Reason, Rejected


#: Bytes of an agent id's digest, by which a window matches an agent's rows across frames: a fixed size, whatever
#: the id's length (up to 128 characters). Two ids share a digest with a chance of about 2**-128.
ID_DIGEST_BYTES = 16
#: Bytes of one agent's row in a session's window: its state (x, y, heading, vx, vy as float64), its id's digest and
#: its type's code (one byte: the type of an agent that is context only, absent from the newest frame).
WINDOW_ROW_BYTES = 5 * 8 + ID_DIGEST_BYTES + 1


def window_bytes(num_history_steps: int, max_agents: int) -> int:
    """The most bytes a session's window of frames holds as arrays: ``num_history_steps`` frames of ``max_agents``
    agents (the agents-per-frame bound), :data:`WINDOW_ROW_BYTES` each."""
    return num_history_steps * max_agents * WINDOW_ROW_BYTES


@dataclass(frozen=True)
class Frame:
    """One frame as a session keeps it: each agent's id digest (``S16``), state (``(A, 5)`` float64) and
    :class:`~datamodules.vocabulary.AgentType` code (``uint8``)."""

    keys: np.ndarray
    states: np.ndarray
    types: np.ndarray

    @classmethod
    def of(cls, agents) -> "Frame":
        """The frame of ``agents`` (``FrameAgent`` s, unique ids)."""
        keys = [hashlib.blake2b(a.id.encode(), digest_size=ID_DIGEST_BYTES).digest() for a in agents]
        return cls(np.array(keys, dtype=f"S{ID_DIGEST_BYTES}"),
                   np.array([a.state for a in agents], dtype=np.float64).reshape(len(agents), 5),
                   np.array([int(AgentType.from_name(a.type)) for a in agents], dtype=np.uint8))

    @property
    def nbytes(self) -> int:
        return self.keys.nbytes + self.states.nbytes + self.types.nbytes


class SessionNotFound(KeyError):
    def __init__(self, session_id: str):
        super().__init__(session_id)
        self.session_id = session_id
        self.message = f"session {session_id!r} is unknown or has expired"


@dataclass(frozen=True)
class ContextAgent:
    """An agent of a window absent from its newest frame: named by its id's digest (a session keeps no ids)."""

    id: str
    type: str
    is_ego: bool = False


@dataclass
class Window:
    """The arrays of one frame's forecast: (A, T, 5) states whose last step is the newest frame, and masks.

    ``agents`` are the newest frame's (``FrameAgent`` s, in its order), then the :class:`ContextAgent` s seen in the
    window but not in that frame, the most recently seen first."""

    agents: list
    states: np.ndarray
    valid: np.ndarray
    ego_index: int

    @property
    def track_ids(self) -> list[str]:
        return [a.id for a in self.agents]


@dataclass
class Session:
    session_id: str
    map_source: object  # its ``lanes`` and ``crosswalks``, parsed once (serve.featurize.MapArrays)
    frames: deque  # of Frame
    nbytes: int  # of the map's arrays and the most its window holds: what the store's budget counts
    expires_at: float  # time.monotonic()
    max_agents: int | None = None  # the most agents a window holds (the server's max_agents)
    lock: threading.Lock = field(default_factory=threading.Lock)

    def observe(self, agents) -> Window:
        """Append one frame (``FrameAgent`` s) and return the window of the agents in it, oldest row first."""
        return self.window(agents, self.record(agents), self.max_agents)

    def record(self, agents) -> list[Frame]:
        """Append one frame (``FrameAgent`` s); returns the frames as of it, oldest first (for :meth:`window`: a
        frame recorded after this one by a concurrent request is not in this frame's window)."""
        frame = Frame.of(agents)
        with self.lock:
            self.frames.append(frame)
            return list(self.frames)

    def window(self, agents, frames: list[Frame], max_agents: int | None = None) -> Window:
        """The window of ``agents`` (those of the newest of ``frames``, in its order, as :meth:`record` returned
        them) and of every other agent with a row in ``frames`` (context, as a stateless request of the same window
        has it), at most ``max_agents`` in all: the newest frame's, then the others, the most recently seen first."""
        steps = self.frames.maxlen
        offset = steps - len(frames)
        keys, types = window_agents(frames, max_agents)
        states = np.zeros((len(keys), steps, 5), dtype=np.float64)
        valid = np.zeros((len(keys), steps), dtype=bool)
        order = np.argsort(keys)
        known = keys[order]
        for t, frame in enumerate(frames):
            # Each row of the frame found among the window's agents (sorted by digest).
            at = np.minimum(np.searchsorted(known, frame.keys), len(known) - 1)
            seen = known[at] == frame.keys
            rows = order[at[seen]]
            states[rows, offset + t] = frame.states[seen]
            valid[rows, offset + t] = True
        context = [ContextAgent(key.hex(), AgentType(int(code)).name.lower())
                   for key, code in zip(keys[len(agents):], types[len(agents):])]
        return Window(
            agents=[*agents, *context],
            states=states,
            valid=valid,
            ego_index=next(i for i, a in enumerate(agents) if a.is_ego),
        )


def window_agents(frames: list[Frame], max_agents: int | None = None) -> tuple[np.ndarray, np.ndarray]:
    """The digests and type codes of the agents with a row in ``frames`` (oldest first): the newest frame's in its
    order, then the others, the most recently seen first (with the type of that sighting), at most ``max_agents``."""
    newest_first = frames[::-1]
    keys = np.concatenate([frame.keys for frame in newest_first])
    types = np.concatenate([frame.types for frame in newest_first])
    _, first = np.unique(keys, return_index=True)  # each agent's most recent row
    first = np.sort(first)[:max_agents]  # the newest frame's rows come first, in its order (its ids are unique)
    return keys[first], types[first]


class SessionStore:
    """At most ``max_sessions`` sessions that hold at most ``max_bytes`` together, each dropped after ``ttl_s``
    without a frame.

    Parameters
    ----------
    num_history_steps : frames in a window (the model's observation steps).
    max_agents : the most agents a frame may have (the server's ``max_agents``).
    clock : monotonic seconds (a parameter for tests).
    on_reject : called with the :class:`Reason` when a session is refused (the metrics).
    max_bytes : the budget of the open sessions, by their arrays' ``nbytes``: each session's map
        (``MapArrays.nbytes``) and the most its window can hold (:func:`window_bytes`), counted from its opening.
    """

    def __init__(self, max_sessions: int, ttl_s: float, num_history_steps: int, max_agents: int,
                 clock=time.monotonic, on_reject=None, max_bytes: float = float("inf")):
        self.on_reject = on_reject or (lambda reason: None)
        self.max_sessions = max_sessions
        self.max_bytes = max_bytes
        self.ttl_s = ttl_s
        self.num_history_steps = num_history_steps
        self.max_agents = max_agents
        self.window_bytes = window_bytes(num_history_steps, max_agents)
        self.clock = clock
        self._sessions: dict[str, Session] = {}
        self._lock = threading.Lock()

    def __len__(self) -> int:
        with self._lock:
            self._purge()
            return len(self._sessions)

    def _purge(self) -> None:
        now = self.clock()
        for key in [k for k, s in self._sessions.items() if s.expires_at <= now]:
            del self._sessions[key]

    @property
    def nbytes(self) -> int:
        """Bytes the open sessions hold (their maps) or may hold (their windows, each at its most)."""
        with self._lock:
            self._purge()
            return self._nbytes()

    def _nbytes(self) -> int:
        return sum(s.nbytes for s in self._sessions.values())

    def create(self, map_source) -> Session:
        """A new session on ``map_source`` (a :class:`serve.featurize.MapArrays`; None: no map), or
        :class:`Rejected` when ``max_sessions`` are open or its map and window would pass ``max_bytes``."""
        map_bytes = 0 if map_source is None else map_source.nbytes
        nbytes = map_bytes + self.window_bytes  # the window at its most: a frame is never refused for memory
        with self._lock:
            self._purge()
            if len(self._sessions) >= self.max_sessions:
                self._reject(Reason.TOO_MANY_SESSIONS,
                             f"{self.max_sessions} sessions are open, the most this replica holds; end one or retry later")
            used = self._nbytes()
            if used + nbytes > self.max_bytes:
                self._reject(Reason.SESSION_MEMORY_FULL,
                             f"the open sessions hold {used} bytes (their maps and windows); this session's {nbytes} "
                             f"more (its map's {map_bytes} and its window's {self.window_bytes}) would pass the "
                             f"budget of {self.max_bytes} bytes; end a session or retry later")
            session = Session(
                session_id=secrets.token_urlsafe(16),
                max_agents=self.max_agents,
                map_source=map_source,
                frames=deque(maxlen=self.num_history_steps),
                nbytes=nbytes,
                expires_at=self.clock() + self.ttl_s,
            )
            self._sessions[session.session_id] = session
            return session

    def _reject(self, reason: Reason, message: str) -> None:
        # Open sessions end within their idle TTL: by then there is room again, unless the client keeps them all.
        self.on_reject(reason)
        raise Rejected(reason, message, retry_after_s=self.ttl_s)

    def get(self, session_id: str) -> Session:
        """The session, its idle timer restarted; :class:`SessionNotFound` if unknown or expired."""
        with self._lock:
            self._purge()
            session = self._sessions.get(session_id)
            if session is None:
                raise SessionNotFound(session_id)
            session.expires_at = self.clock() + self.ttl_s
            return session

    def delete(self, session_id: str) -> None:
        with self._lock:
            self._purge()
            if self._sessions.pop(session_id, None) is None:
                raise SessionNotFound(session_id)

    def wall_expiry(self, session: Session) -> float:
        """The session's expiry as Unix time."""
        return time.time() + (session.expires_at - self.clock())
