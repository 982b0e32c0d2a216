"""MAVLink as it goes over the wire, for everything of Columba that speaks it raw.

``codec`` (framing, CRC, fast encoding and decoding over pymavlink), ``signing`` (MAVLink 2
message signing), ``modes`` (PX4 flight modes in ``custom_mode``) and ``boot_clock`` (when a
vehicle took a sample, from its ``time_boot_ms``).  Used by the
simulator and by the daemon's monitor; it imports nothing else of Columba.
"""
