"""CAN codec of the bus contract (``dbc/rollover.dbc``, ``../shared/docs/CAN.md``).

* :func:`load_database` compiles the DBC into layout tables, once;
* :class:`FrameParser` is the live path (one frame at a time, E2E and health
  checks, one ``valid`` flag);
* :class:`FrameEncoder` encodes frames with E2E protection and running counters.

The live path's throughput against cantools (and a numpy batch decoder,
:mod:`sim.can_batch`) is measured by :mod:`sim.can_bench`.

Encode a sensor sample and decode it::

    db = load_database()
    enc = FrameEncoder(db)
    can_id, data = enc.encode_frame("BodyMotion", {"RollAngle": 1.5, "RollRate": -2.0,
                                                   "Heave": 3.0, "VerticalAccel": None})
    parser = FrameParser(db, db.received_by("RolloverSvc"))
    parser.update(0.0, can_id, data)          # -> "BodyMotion"
    parser.values["BodyMotion"]["RollAngle"]  # -> 1.5 [deg]; VerticalAccel is NaN
"""

from .database import CanDatabase, E2EConfig, MessageLayout, SignalLayout, load_database
from .e2e import P01Receiver, P01Status
from .encoder import FrameEncoder
from .parser import FrameParser, MessageHealth, ParserStats

__all__ = [
    "CanDatabase",
    "E2EConfig",
    "FrameEncoder",
    "FrameParser",
    "MessageHealth",
    "MessageLayout",
    "P01Receiver",
    "P01Status",
    "ParserStats",
    "SignalLayout",
    "load_database",
]
