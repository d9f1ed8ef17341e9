"""The receiving end of an LCM channel: decoded messages queued with their arrival time, and the
wire's faults (a delay, a fraction lost) applied on the way in.

:class:`Inbox` subscribes to one channel of a :class:`~pydrake.lcm.DrakeLcm`; its handler only
decodes and queues (no control work in LCM's callback), and :meth:`Inbox.take` hands the
messages whose (delayed) arrival time has come. ``clock`` is the receiving process's clock: the
wall clock in real time, the robot's simulated time in the deterministic tests.
"""

from __future__ import annotations

import collections

import numpy as np

from mami_drake.robot.settings import WireFaults

__all__ = ["Inbox"]


class Inbox:
    """The messages of one channel, in arrival order.

    Attributes: ``received`` (messages seen on the wire), ``dropped`` (lost by the faults),
    ``undecodable`` (not of the channel's type).
    """

    def __init__(self, lcm, channel: str, lcm_type, *, clock, faults: WireFaults = WireFaults()):
        self._type = lcm_type
        self._clock = clock
        self._faults = faults
        self._rng = np.random.default_rng(faults.seed)
        self._queue: collections.deque = collections.deque()
        self.received = self.dropped = self.undecodable = 0
        self.channel = channel
        self._subscription = lcm.Subscribe(channel, self._handle)

    def _handle(self, data: bytes) -> None:
        self.received += 1
        if self._faults.drop > 0 and self._rng.random() < self._faults.drop:
            self.dropped += 1
            return
        try:
            msg = self._type.decode(data)
        except ValueError:
            self.undecodable += 1
            return
        arrival = self._clock()
        self._queue.append((arrival + self._faults.delay, arrival, msg))

    def take(self) -> list:
        """The (arrival time, message) pairs due by now, oldest first (removed from the inbox)."""
        now = self._clock()
        out = []
        while self._queue and self._queue[0][0] <= now:
            due, arrival, msg = self._queue.popleft()
            out.append((max(due, arrival), msg))
        return out

    def pending(self) -> int:
        """Messages received but not yet due (the delay)."""
        return len(self._queue)
