"""The vendor drivers behind the :class:`~atomlib.instrument.Microscope` protocol, and their wire formats.

``createc`` (STMAFM COM) with ``createc_dat`` (``.dat`` files, DAC/channel numbers); ``nanonis`` (TCP client)
with ``nanonis_wire`` (the vendor's TCP protocol). They import only :mod:`atomlib.instrument`, never the
simulator; :mod:`atomlib.backends` opens them by name, on hardware or on the simulator's twins.
"""
