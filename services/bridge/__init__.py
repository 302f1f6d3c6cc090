"""Drive bridge: serves the protocols drive keys on one side and talks a real drive protocol on the other.

The pure LinMot LinUDP V2 codec is :mod:`protocols.linudp` (the emulator's LinUDP face speaks it too);
``endpoint`` is the field-bus seam (:class:`DriveEndpoint`) and its LinUDP implementation.
"""

from protocols.linudp import LinUdpError as LinUdpError
from services.bridge.endpoint import DriveControl as DriveControl
from services.bridge.endpoint import DriveDemand as DriveDemand
from services.bridge.endpoint import DriveEndpoint as DriveEndpoint
from services.bridge.endpoint import DriveReading as DriveReading
from services.bridge.endpoint import LinUdpEndpoint as LinUdpEndpoint
from services.bridge.endpoint import LinUdpEndpointConfig as LinUdpEndpointConfig
from services.bridge.endpoint import LinUdpLink as LinUdpLink
from services.bridge.endpoint import LinUdpLinkConfig as LinUdpLinkConfig
