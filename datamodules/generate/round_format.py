"""Generated rounD recordings (LEVELX_FORMAT.md): inD's files and writer with rounD's classes, site and map folder.

``out_dir/data/XX_{tracks,tracksMeta,recordingMeta}.csv`` at 25 Hz with inD's columns, and
``out_dir/maps/lanelets/0_neuweiler/location0.osm`` (rounD v1.1's layout), on the roundabout of the scenario
library. Only location 0 is generated: it is the one site whose recordingMeta constants (UTM origin,
orthoPxToMeter, from recording 06) the notes give. The writer is :mod:`datamodules.generate.ind_format`'s.
"""

from __future__ import annotations

from datamodules.generate.demand import DemandLevel
from datamodules.generate.ind_format import LevelXGenerator, Site
from datamodules.generate.networks import NetworkKind
from datamodules.generate.recording import AgentClass
from datamodules.levelx_formats import ROUND

#: rounD's speed limit in recording 06 (m/s).
ROUND_SPEED_LIMIT = 13.8889

ROUND_GENERATOR = LevelXGenerator(
    fmt=ROUND,
    sites=(Site(0, 301221.3650, 5641501.3410, 0.01016015136165888, NetworkKind.ROUNDABOUT),),
    # rounD's own class names; SUMO's classes map one to one (rounD's van and trailer are not simulated).
    classes=(
        (AgentClass.CAR, "car"),
        (AgentClass.TRUCK, "truck"),
        (AgentClass.BUS, "bus"),
        (AgentClass.MOTORCYCLE, "motorcycle"),
        (AgentClass.BICYCLE, "bicycle"),
        (AgentClass.PEDESTRIAN, "pedestrian"),
    ),
    vru_classes=("pedestrian", "bicycle"),
    # A roundabout is mostly cars (recording 06: 12 VRUs of 770 tracks): steady entries, few pedestrians.
    demand=DemandLevel(vehicles_per_source=(0.08, 0.16), pedestrians=(0.02, 0.06)),
    speed_limit=ROUND_SPEED_LIMIT,
    map_file="location{location_id}.osm",
    anchor_junction=None,
    drone_motion=True,
)
