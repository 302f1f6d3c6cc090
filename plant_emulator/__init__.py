"""plant_emulator: two LinMot-style drives on one rigid axis (paper §4, Fig. 7), pure core + Zenoh node."""

from .config import AxisConfig as AxisConfig
from .config import ConfigError as ConfigError
from .config import DriveConfig as DriveConfig
from .config import EmulatorConfig as EmulatorConfig
from .config import EncoderConfig as EncoderConfig
from .config import MotorConfig as MotorConfig
from .config import TimingConfig as TimingConfig
from .config import config_from_mapping as config_from_mapping
from .config import load_config as load_config
from .drive import CurrentDemand as CurrentDemand
from .drive import DemandLaw as DemandLaw
from .drive import DriveOutput as DriveOutput
from .drive import LinMotDrive as LinMotDrive
from .emulator import PlantEmulator as PlantEmulator
from .physics import AxisState as AxisState
from .physics import CurrentLoop as CurrentLoop
from .physics import Encoder as Encoder
from .physics import RigidAxis as RigidAxis
