"""Monitor service: accounts every frame of the rig (``RigKeys.monitored``), records it to Rerun."""

from services.monitor.accounting import FrameAccounting as FrameAccounting
from services.monitor.accounting import RejectReason as RejectReason
from services.monitor.accounting import StreamStats as StreamStats
from services.monitor.columns import BlockKind as BlockKind
from services.monitor.columns import ColumnBatcher as ColumnBatcher
from services.monitor.columns import ColumnBlock as ColumnBlock
from services.monitor.columns import SeriesGroup as SeriesGroup
from services.monitor.core import MonitorConfig as MonitorConfig
from services.monitor.core import MonitorCore as MonitorCore
from services.monitor.summary import build_summary as build_summary
