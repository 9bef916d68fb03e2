"""Generated datasets: traffic simulated by Eclipse SUMO, written in real dataset formats.

:mod:`networks` (the scenario library) and :mod:`demand` feed :mod:`simulation`, which runs SUMO through
:mod:`sumo_engine` and returns the in-memory map and recording of :mod:`recording`. The writers
(:mod:`av2_format`; :mod:`ind_format`, whose levelX writer :mod:`round_format` and :mod:`exid_format` configure;
:mod:`highd_format`; :mod:`interaction_format`) are the only format-specific code, and :mod:`lane_neighbours` finds
the neighbour vehicles that exiD and highD list.
"""
