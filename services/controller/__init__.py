"""Position controller of motor A: P position / PI velocity cascade step object (paper §4) and its node."""

from services.controller.core import CascadeLaw as CascadeLaw
from services.controller.core import ControllerConfig as ControllerConfig
from services.controller.core import PositionController as PositionController
from services.controller.core import SetpointChoice as SetpointChoice
from services.controller.core import SetpointSelector as SetpointSelector
from services.controller.core import SetpointStatus as SetpointStatus
