"""A deterministic harness for the live service: real frames on python-can's virtual
bus, the service's own loop turned by the test, and the frames' clock set by the test.

The sender bus keeps the frames' timestamps (``preserve_timestamps``), and the
service's clock is the time of the frame last sent, so a run does not depend on
how busy the machine is. ``listener`` sees everything the service sends.
"""

from __future__ import annotations

import itertools
import tempfile
from collections.abc import Iterable
from pathlib import Path

import can

from service.onboard.recorder import Recorder
from service.onboard.runtime import RolloverService, ServiceConfig, open_link
from service.vehicle.params import Vehicle, load_vehicle
from sim.offline import write_drive
from sim.scenarios import get_scenario

_channels = itertools.count()


def scenario_frames(
    name: str, seconds: float | None = None, seed: int = 0
) -> list[tuple[float, int, bytes]]:
    """(t [s], id, data) of the sensor frames of a simulated scenario (sim time)."""
    with tempfile.TemporaryDirectory(prefix="rollover-test-") as tmp:
        path = Path(tmp) / "frames.log"
        write_drive(get_scenario(name).build(seed, seconds), load_vehicle(), None, candump=path)
        return [(m.timestamp, m.arbitration_id, bytes(m.data)) for m in can.LogReader(path)]


class Harness:
    """The service on a virtual bus of its own, driven frame by frame."""

    def __init__(
        self,
        *,
        vehicle: Vehicle | None = None,
        record: Path | None = None,
        config: ServiceConfig | None = None,
        t0: float = 0.0,
        **service_kwargs: object,
    ) -> None:
        self.channel = f"harness-{next(_channels)}"
        speedup = config.speedup if config is not None else 1.0
        self.now = t0 - 0.5
        self.link = open_link("virtual", self.channel, None)
        self.sender = can.Bus(interface="virtual", channel=self.channel, preserve_timestamps=True)
        self.listener = can.Bus(interface="virtual", channel=self.channel)
        self.recorder = Recorder(record) if record is not None else None
        self.service = RolloverService(
            self.link,
            vehicle or load_vehicle(),
            config,
            recorder=self.recorder,
            clock=lambda: self.now * speedup,
            **service_kwargs,  # type: ignore[arg-type]
        )
        self.sent: list[can.Message] = []
        self.started = self.now
        """When the service started [s] (its clock)."""
        self.service.start()
        self.advance(t0)  # the address claim settles (250 ms)

    def send(self, t: float, can_id: int, data: bytes, *, is_extended: bool = True) -> None:
        """Put one frame on the bus stamped ``t`` [s] and let the service take it."""
        self.now = max(self.now, t)
        self.sender.send(
            can.Message(timestamp=t, arbitration_id=can_id, data=data, is_extended_id=is_extended)
        )
        self.drain()

    def drain(self) -> None:
        """Turn the service's loop until its receive queue is empty."""
        while self.link.bus is not None and not self.link.bus.queue.empty():  # type: ignore[attr-defined]
            self.service.poll(0.0)
        self.service.poll(0.0)

    def advance(self, t: float) -> None:
        """Let the clock run to ``t`` [s] with no frames (deadlines, silence)."""
        step = 0.005
        while self.now + step <= t:
            self.now += step
            self.service.poll(0.0)
        self.now = max(self.now, t)
        self.service.poll(0.0)

    def play(self, frames: Iterable[tuple[float, int, bytes]]) -> None:
        """Send frames in order, the clock following their timestamps."""
        for t, can_id, data in frames:
            if t > self.now + 0.005:
                self.advance(t)
            self.send(t, can_id, data)

    def received(self) -> list[can.Message]:
        """Everything the service sent since the last call (from the listener)."""
        out = []
        while (msg := self.listener.recv(0.0)) is not None:
            out.append(msg)
        self.sent.extend(out)
        return out

    def close(self) -> None:
        """Shut down the buses and finish the recording."""
        self.received()
        self.link.close()
        self.sender.shutdown()
        self.listener.shutdown()
        if self.recorder is not None:
            self.recorder.close()
