"""Chest IMU (LP-RESEARCH LPMS).

Modules
-------
lpbus
    LP-BUS codec (pure): frames, commands of both firmware generations, data packets.
"""
