"""Devices behind small Protocols: the pressure board and the camera (sim and real)."""
