"""Heart rate (World Famous Electronics PulseSensor on an Arduino/Teensy).

Modules
-------
pulsesensor
    Serial line protocol codec (pure): ``S``/``B``/``Q`` lines and the plotter CSV.
beats
    Host-side PPG beat detection from raw samples.
"""
