"""Generated datasets: traffic simulated by Eclipse SUMO, written in real dataset formats.

:mod:`networks` (the scenario library) and :mod:`demand` feed :mod:`simulation`, which runs SUMO through
:mod:`sumo_engine` and returns the in-memory map and recording of :mod:`recording`. The writers
(:mod:`av2_format`, :mod:`ind_format`) are the only format-specific code.
"""
