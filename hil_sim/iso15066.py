"""ISO/TS 15066 body-region data: defined with the firmware (its speed limiter needs it, and the firmware
sits below the simulator), the same table the simulator's contacts use."""
from joint_firmware.iso15066 import REGIONS, BodyRegion  # noqa: F401
