"""rc-hil wire contract: key-expressions, frames, units, and (in submodules) the bus and Zenoh set-up.

Nobody outside this package builds a key string or a frame dict by hand.

Key-expressions (``rig`` default ``bench``; axis ``A`` = position-controlled motor, ``B`` = load motor)
-------------------------------------------------------------------------------------------------------
============================================  ==========================  ===============================
key                                           frame                       who -> whom, when
============================================  ==========================  ===============================
``hil/{rig}/drive/{axis}/feedback``           :class:`DriveFeedback`      drive -> controllers, every Ts
``hil/{rig}/drive/{axis}/command``            :class:`DriveCommand`       controller -> drive, every Ts
``hil/{rig}/trajectory/{axis}/setpoint``      :class:`Setpoint`, or       trajectory -> controller,
                                              a :class:`FrameBatch`       L samples ahead of use
``hil/{rig}/trajectory/{axis}/knot``          :class:`KnotFrame`          trajectory -> monitor, per knot
``hil/{rig}/trajectory/{axis}/cycle``         :class:`CycleFrame`         trajectory -> monitor, per period
``hil/{rig}/service/{name}/health``           :class:`HealthFrame`        every service -> monitor, ~2 Hz;
                                                                          also its liveliness token
``hil/{rig}/record/{group}/{axis}/{kind}``    :class:`RecordColumns`      publisher of that control key ->
                                              (a :class:`FrameBatch`      monitor (and the trajectory:
                                              for bytes that are not a    feedback A), every 50 / 100 frames
                                              frame)
``hil/{rig}/service/*/health``                (query / subscription)      alive services
============================================  ==========================  ===============================

The monitor subscribes to :meth:`RigKeys.monitored`: the record keys, knot, cycle and health; never to
the control keys themselves, so a control frame is delivered once, to the service in the loop.

Build them with :class:`RigKeys` (``RigKeys("bench").feedback(Axis.A)``), split them with
:func:`parse_key`. Rig, axis and service names are single key chunks: empty names and names containing
``/``, ``*``, ``$``, ``#`` or ``?`` raise ``ValueError`` naming the parameter.

Frames are msgpack arrays ``[SCHEMA_VERSION, FrameType, *fields]``; see :mod:`protocols.frames`.
Stream classes (QoS) per key: feedback, command and setpoint are ``StreamClass.CONTROL``; knot, cycle,
health are ``StreamClass.MONITOR``, the record keys ``StreamClass.RECORD`` (see :mod:`protocols.bus` and
:mod:`protocols.zenoh_bus`).
"""

from protocols.frames import SCHEMA_VERSION as SCHEMA_VERSION
from protocols.frames import ControlWord as ControlWord
from protocols.frames import CycleFrame as CycleFrame
from protocols.frames import DriveCommand as DriveCommand
from protocols.frames import DriveFeedback as DriveFeedback
from protocols.frames import DriveState as DriveState
from protocols.frames import DriveTiming as DriveTiming
from protocols.frames import ErrorCode as ErrorCode
from protocols.frames import Frame as Frame
from protocols.frames import FrameBatch as FrameBatch
from protocols.frames import FrameType as FrameType
from protocols.frames import HealthFrame as HealthFrame
from protocols.frames import HealthStatus as HealthStatus
from protocols.frames import KnotFrame as KnotFrame
from protocols.frames import ProtocolError as ProtocolError
from protocols.frames import RecordColumns as RecordColumns
from protocols.frames import RecordTable as RecordTable
from protocols.frames import Setpoint as Setpoint
from protocols.frames import StatusWord as StatusWord
from protocols.frames import WarnWord as WarnWord
from protocols.frames import decode_any as decode_any
from protocols.frames import decode_frames as decode_frames
from protocols.frames import decode_record as decode_record
from protocols.frames import decode_record_table as decode_record_table
from protocols.frames import encode_all as encode_all
from protocols.keys import DEFAULT_RIG as DEFAULT_RIG
from protocols.keys import Axis as Axis
from protocols.keys import KeyKind as KeyKind
from protocols.keys import ParsedKey as ParsedKey
from protocols.keys import RigKeys as RigKeys
from protocols.keys import parse_key as parse_key
from protocols.keys import validate_name as validate_name
from protocols.units import EncoderScale as EncoderScale
