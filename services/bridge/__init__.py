"""Drive bridge: serves the protocols drive keys on one side and talks a real drive protocol on the other.

``linudp`` is the pure LinMot LinUDP V2 codec, ``mapping`` the one place where LinUDP data meets the
protocols frames, ``endpoint`` the field-bus seam (:class:`DriveEndpoint`) and its LinUDP implementation.
"""

from services.bridge.endpoint import DriveControl as DriveControl
from services.bridge.endpoint import DriveDemand as DriveDemand
from services.bridge.endpoint import DriveEndpoint as DriveEndpoint
from services.bridge.endpoint import DriveReading as DriveReading
from services.bridge.endpoint import LinUdpEndpoint as LinUdpEndpoint
from services.bridge.endpoint import LinUdpEndpointConfig as LinUdpEndpointConfig
from services.bridge.endpoint import LinUdpLink as LinUdpLink
from services.bridge.endpoint import LinUdpLinkConfig as LinUdpLinkConfig
from services.bridge.linudp import LinUdpError as LinUdpError
