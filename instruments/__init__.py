"""instruments: the hardware boundary (camera and telescope interfaces, wire protocol, drivers)."""
