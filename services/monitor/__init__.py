"""Monitor service: accounts every frame of the rig (``RigKeys.monitored``), records it to Rerun."""

from services.monitor.core import BlockKind as BlockKind
from services.monitor.core import ColumnBatcher as ColumnBatcher
from services.monitor.core import ColumnBlock as ColumnBlock
from services.monitor.core import FrameAccounting as FrameAccounting
from services.monitor.core import MonitorConfig as MonitorConfig
from services.monitor.core import MonitorCore as MonitorCore
from services.monitor.core import RejectReason as RejectReason
from services.monitor.core import SeriesGroup as SeriesGroup
from services.monitor.core import StreamStats as StreamStats
from services.monitor.core import build_summary as build_summary
