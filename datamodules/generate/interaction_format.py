"""Generated INTERACTION data (INTERACTION_FORMAT.md) in both layouts, on the roundabout, junction and merge of the
scenario library, at 10 Hz.

- Full recordings: ``out_dir/recorded_trackfiles/<SCENARIO>/vehicle_tracks_NNN.csv`` (NNN from 000 per scenario),
  and ``pedestrian_tracks_NNN.csv`` where the recording has pedestrians or cyclists (the 8 columns up to ``vy``,
  ids ``P1``, ``P2``..., agent_type ``pedestrian/bicycle``). Vehicles (SUMO's cars, trucks, buses and motorcycles)
  are ``car``, ids from 1, frames from 1, ``timestamp_ms`` = 100 x frame_id, ``psi_rad`` counter-clockwise from +x.
- Challenge cases: ``out_dir/{train,val,test_multi-agent}/<SCENARIO>_{train,val,obs}.csv``: each recording cut
  into consecutive 4 s cases (40 frames, frames and ids from 1 in each case, ``case_id`` written as a float), the
  first :data:`TRAIN_SHARE` of each recording's cases in train, then val, then test (:func:`case_splits`: never
  overlapping in time). A test case holds its :data:`OBSERVED_FRAMES` observed frames alone, with
  ``track_to_predict`` and ``interesting_agent`` (:func:`case_marks`) after the other columns, both written as
  floats as ``case_id`` is.
- Maps: ``out_dir/maps/<SCENARIO>.osm``, Lanelet2 with node lat/lon the inverse UTM zone 31 of (x + UTM31 easting
  of (0, 0), y): the tracks' own frame, as INTERACTION's maps are. The site's centre is put at
  :data:`SITE_CENTRE` so that every coordinate is positive (northern hemisphere, like the notes' test map).

One SUMO run per recording (``--step-length 0.1``), after :data:`~datamodules.generate.ind_format.WARMUP_S` of
warm-up; everything is deterministic in ``seed``. No real INTERACTION data is used: the files only share its layout.
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np
import polars as pl

from datamodules.generate.demand import DemandLevel
from datamodules.generate.ind_format import (
    DEFAULT_DURATION_S,
    WARMUP_S,
    _write_csv,
    network_road_map,
    recording_settings,
    site_centre,
    write_generation_summary,
    write_lanelet_osm,
    write_recordings,
)
from datamodules.generate.networks import NetworkKind, NetworkSpec
from datamodules.generate.provenance import (
    FINISHED_FOLDER,
    finished_part,
    generating_into,
    record_finished,
    write_if_changed,
)
from datamodules.generate.recording import AgentClass, Recording
from datamodules.generate.simulation import draw_network, run_sumo
from datamodules.ind_map import INTERACTION_UTM_ZONE, interaction_origin
from datamodules.interaction_reader import CASE_COLUMNS, CASE_FOLDERS, TEST_COLUMNS, VEHICLE_COLUMNS
from datamodules.scene import write_atomic

STEP_MS = 100
#: Scenario names (INTERACTION's) and the network each is generated on; recordings cycle through them.
SCENARIOS = (
    ("DR_USA_Roundabout_FT", NetworkKind.ROUNDABOUT),
    ("DR_USA_Intersection_EP0", NetworkKind.FOUR_WAY_UNSIGNALISED),
    ("DR_CHN_Merging_ZS", NetworkKind.MERGE),
)
SITE_CENTRE = np.array([1000.0, 1000.0])
CASE_FRAMES = 40
#: A test case's observed frames (1 s), the frames its file holds; the rest of its 40 are the future it hides.
OBSERVED_FRAMES = 10
#: The share of each recording's cases in train (the first ones); the rest go to val, then test (see case_splits).
TRAIN_SHARE = 0.7
VRU_CLASSES = (AgentClass.PEDESTRIAN, AgentClass.BICYCLE)
INTERACTION_DEMAND = DemandLevel(vehicles_per_source=(0.1, 0.2), pedestrians=(0.05, 0.15))


def scenario_network(index: int, seed: int) -> NetworkSpec:
    return draw_network(SCENARIOS[index][1], [int(seed), 3000 + int(index)])


def _agent_rows(sim: Recording, offset: np.ndarray, agents: np.ndarray, first: int, last: int) -> dict:
    """Rows of ``agents`` over steps ``first..last`` (inclusive) where valid, agent-major, as arrays."""
    sub = sim.valid[agents, first : last + 1]
    a, s = np.nonzero(sub)
    agent, step = agents[a], s + first
    return {
        "agent": agent,
        "step": step,
        "x": sim.positions[agent, step, 0] + offset[0],
        "y": sim.positions[agent, step, 1] + offset[1],
        "vx": sim.velocities[agent, step, 0],
        "vy": sim.velocities[agent, step, 1],
        "psi_rad": np.angle(np.exp(1j * sim.headings[agent, step])),
        "length": sim.lengths[agent],
        "width": sim.widths[agent],
    }


def _table(rows: dict, names: np.ndarray, frame_of_step, agent_type: str, columns) -> pl.DataFrame:
    frame = frame_of_step(rows["step"])
    data = {"track_id": names, "frame_id": frame, "timestamp_ms": frame * STEP_MS, "agent_type": agent_type}
    data.update({k: rows[k] for k in ("x", "y", "vx", "vy", "psi_rad", "length", "width")})
    return pl.DataFrame({k: data[k] for k in columns}).with_columns(pl.col("agent_type").cast(pl.Utf8))


def _ordinal_names(agent: np.ndarray) -> np.ndarray:
    """1, 2, ... per distinct agent in order of appearance (rows are agent-major)."""
    new = np.r_[True, agent[1:] != agent[:-1]] if agent.size else np.zeros(0, bool)
    return np.cumsum(new)


def write_recording(out_dir: Path, scenario_index: int, number: int, recording_index: int, seed: int,
                    duration_s: float, level=None) -> dict:  # fmt: skip
    """Simulate one recording of scenario ``scenario_index`` and write its track files; returns its summary with its
    cases (which :func:`generate_interaction_dataset` writes, with every other recording's of the scenario).

    A recording an earlier run of the same settings finished (killed later) is not simulated again: its summary and
    its cases come back from what that run recorded (:func:`~datamodules.generate.provenance.finished_part`).
    """
    name = f"recording_{recording_index:03d}"
    cases_file = Path(out_dir) / FINISHED_FOLDER / f"{name}.cases.parquet"  # one of its files: checked as they are
    finished = finished_part(out_dir, name)
    cases = _read_cases(cases_file) if finished is not None else None
    if cases is not None:
        return {**finished, "cases": cases}
    scenario = SCENARIOS[scenario_index][0]
    num_steps = int(round(duration_s * 1000 / STEP_MS))
    run = run_sumo(
        scenario_network(scenario_index, seed), [int(seed), int(recording_index), 3],
        end_s=WARMUP_S + duration_s, step_s=STEP_MS / 1000, level=level or INTERACTION_DEMAND,
        drone_motion=True,
    )  # fmt: skip
    sim = run.recording.window(int(round(WARMUP_S * 1000 / STEP_MS)), num_steps)
    offset = SITE_CENTRE - site_centre(run.road_map, None)
    is_vru = np.array([c in VRU_CLASSES for c in sim.agent_classes], dtype=bool)
    vehicles, vrus = np.flatnonzero(~is_vru), np.flatnonzero(is_vru)
    folder = Path(out_dir) / "recorded_trackfiles" / scenario
    folder.mkdir(parents=True, exist_ok=True)
    rows = _agent_rows(sim, offset, vehicles, 0, num_steps - 1)
    vehicle_table = _table(rows, _ordinal_names(rows["agent"]), lambda s: s + 1, "car", VEHICLE_COLUMNS)
    num_pedestrians, files = 0, []
    if len(vrus):
        ped = _agent_rows(sim, offset, vrus, 0, num_steps - 1)
        names = np.array([f"P{k}" for k in _ordinal_names(ped["agent"])], dtype=object)
        num_pedestrians = len(np.unique(ped["agent"]))
        table = _table(ped, names, lambda s: s + 1, "pedestrian/bicycle", VEHICLE_COLUMNS[:8])
        files.append(folder / f"pedestrian_tracks_{number:03d}.csv")
        _write_csv(table, files[-1], float_precision=3)
    # The vehicle file last: a recording is listed by its vehicle file.
    files.append(folder / f"vehicle_tracks_{number:03d}.csv")
    _write_csv(vehicle_table, files[-1], float_precision=3)
    cases = _cases(sim, offset, is_vru, num_steps)
    _write_cases(cases_file, cases)
    summary = {"scenario": scenario, "number": number, "num_steps": num_steps,
               "num_vehicles": len(np.unique(rows["agent"])), "num_pedestrians": num_pedestrians,
               "num_rows": vehicle_table.height}  # fmt: skip
    record_finished(out_dir, name, summary, [*files, cases_file])
    return {**summary, "cases": cases}


def _write_cases(path: Path, cases: dict[str, list[pl.DataFrame]]) -> None:
    """A recording's cases (:func:`_cases`) in one parquet file, each row tagged with its split and case number, so
    that a resumed run writes the case files as the run that simulated the recording would have."""
    tagged = [table.with_columns(_split=pl.lit(split), _case=pl.lit(k))
              for split, tables in cases.items() for k, table in enumerate(tables)]  # fmt: skip
    # The marks' columns even where there is no case: they tell this file from an older generator's (_read_cases).
    empty = pl.DataFrame(schema={"_split": pl.Utf8, "_case": pl.Int32, **dict.fromkeys(TEST_COLUMNS, pl.Float64)})
    table = pl.concat(tagged, how="vertical") if tagged else empty
    write_atomic(path, lambda handle: table.write_parquet(handle))


def _read_cases(path: Path) -> dict[str, list[pl.DataFrame]] | None:
    """The cases :func:`_write_cases` wrote, as :func:`_cases` returned them; None for a file an older generator
    wrote, without test cases or their marks, so that the recording is simulated again rather than resumed without
    its test cases."""
    table = pl.read_parquet(path)
    if not set(TEST_COLUMNS) <= set(table.columns):
        return None
    cases: dict[str, list[pl.DataFrame]] = {split: [] for split in CASE_FOLDERS}
    if table.height:
        for part in table.partition_by(["_split", "_case"], maintain_order=True):
            cases[part["_split"][0]].append(part.drop("_split", "_case"))
    return cases


def case_splits(num_cases: int) -> list[str]:
    """The split of each of a recording's ``num_cases`` consecutive cases, in time order: the first
    :data:`TRAIN_SHARE` (rounded up) in train, the rest halved between val and then test (val the larger half), so
    that the splits never overlap in time. 10 cases (a 40 s recording): 7 train, 2 val, 1 test."""
    # Rounded first: 0.7 * 10 is 7.000000000000001 in floats, whose ceiling took an eighth case.
    num_train = int(np.ceil(round(TRAIN_SHARE * num_cases, 6))) if num_cases > 1 else num_cases
    rest = num_cases - num_train
    num_val = (rest + 1) // 2
    return ["train"] * num_train + ["val"] * num_val + ["test"] * (rest - num_val)


def case_marks(sim: Recording, is_vru: np.ndarray, agents: np.ndarray, first: int) -> tuple[np.ndarray, np.ndarray]:
    """``track_to_predict`` and ``interesting_agent`` of ``agents`` (distinct) in the case from step ``first``.

    To predict: every agent observed at the present (the last observed frame) and over the whole future, the agents
    whose future the challenge scores. Interesting (the ego): of the cars observed over all the case's frames, the
    one nearest the mean position of the agents observed at the present (the extractor's rule for files without
    marks); observed from the case's first frame, it makes a test case span its observed frames. No ego (all
    False): the case has no such car.
    """
    present = first + OBSERVED_FRAMES - 1
    at_present = sim.valid[agents, present]
    to_predict = at_present & sim.valid[agents, present + 1 : first + CASE_FRAMES].all(axis=1)
    interesting = np.zeros(len(agents), dtype=bool)
    candidates = np.flatnonzero(~is_vru[agents] & sim.valid[agents, first : first + CASE_FRAMES].all(axis=1))
    if candidates.size:
        centre = sim.positions[agents[at_present], present].mean(axis=0)
        distance = np.linalg.norm(sim.positions[agents[candidates], present] - centre, axis=1)
        interesting[candidates[np.argmin(distance)]] = True
    return to_predict, interesting


def _case_table(sim: Recording, offset: np.ndarray, is_vru: np.ndarray, first: int, split: str) -> pl.DataFrame | None:
    """The case from step ``first`` (without its case_id), its marks (:func:`case_marks`) in every row: all its
    frames, or for a test case its observed frames alone. None where it has no rows, or is a test case without an
    ego (:func:`case_marks`), which the reader could not read (a test case must mark one)."""
    frames = OBSERVED_FRAMES if split == "test" else CASE_FRAMES
    rows = _agent_rows(sim, offset, np.arange(len(sim.agent_ids)), first, first + frames - 1)
    if not rows["agent"].size:
        return None
    agents, index = np.unique(rows["agent"], return_inverse=True)
    to_predict, interesting = case_marks(sim, is_vru, agents, first)
    if split == "test" and not interesting.any():
        return None
    vru = is_vru[rows["agent"]]
    table = _table(rows, _ordinal_names(rows["agent"]), lambda s: s - first + 1, "car", VEHICLE_COLUMNS)
    return table.with_columns(
        agent_type=pl.Series(np.where(vru, "pedestrian/bicycle", "car")),
        track_to_predict=pl.Series(to_predict[index].astype(np.float64)),
        interesting_agent=pl.Series(interesting[index].astype(np.float64)),
    )


def _cases(sim: Recording, offset: np.ndarray, is_vru: np.ndarray, num_steps: int) -> dict[str, list[pl.DataFrame]]:
    """The recording cut into consecutive 40-frame cases (:func:`case_splits`): ``{split: [case tables without
    case_id]}``."""
    out: dict[str, list[pl.DataFrame]] = {split: [] for split in CASE_FOLDERS}
    for k, split in enumerate(case_splits(num_steps // CASE_FRAMES)):
        table = _case_table(sim, offset, is_vru, k * CASE_FRAMES, split)
        if table is not None:
            out[split].append(table)
    return out


def _write_case_files(out: Path, scenario: str, tables: dict[str, list[pl.DataFrame]]) -> dict[str, int]:
    """Each split's cases of ``scenario`` (every recording's, in order) in its file, numbered from 1; a test file
    with the marks' columns (:data:`~datamodules.interaction_reader.TEST_COLUMNS`), the others without."""
    counts = {}
    for split, parts in tables.items():
        if not parts:
            continue
        folder, suffix = CASE_FOLDERS[split]
        columns = [*CASE_COLUMNS, *(TEST_COLUMNS if split == "test" else ())]
        numbered = [t.with_columns(case_id=pl.lit(float(i + 1))) for i, t in enumerate(parts)]
        table = pl.concat(numbered).select(columns)
        (out / folder).mkdir(parents=True, exist_ok=True)
        # As the maps: a rerun keeps the file (and its preprocessing cache) of cases it would write again.
        write_if_changed(out / folder / f"{scenario}{suffix}", table.write_csv(float_precision=3).encode())
        counts[split] = len(parts)
    return counts


def generate_interaction_dataset(
    out_dir: str | Path,
    num_recordings: int,
    seed: int,
    *,
    duration_s: float = DEFAULT_DURATION_S,
    num_workers: int | None = None,
    progress: bool = True,
    level: DemandLevel | None = None,
) -> dict:
    """Write ``num_recordings`` recordings (cycling :data:`SCENARIOS`), their cases and the scenarios' maps; a folder
    generated with other settings is refused with a ``DataError``
    (:func:`~datamodules.generate.provenance.claim_folder`)."""
    start = time.perf_counter()
    out = Path(out_dir)
    with generating_into(out, recording_settings("interaction", num_recordings, seed, duration_s, level)):
        x0, y0 = interaction_origin()
        scenario_of = [i % len(SCENARIOS) for i in range(num_recordings)]
        maps = {}
        for index in sorted(set(scenario_of)):
            road_map = network_road_map(scenario_network(index, seed))
            offset = SITE_CENTRE - site_centre(road_map, None)
            path = out / "maps" / f"{SCENARIOS[index][0]}.osm"
            maps[SCENARIOS[index][0]] = write_lanelet_osm(path, road_map, x0, y0, offset, zone=INTERACTION_UTM_ZONE)
        jobs = [
            (out, index, scenario_of[:i].count(index), i, seed, duration_s, level) for i, index in enumerate(scenario_of)
        ]
        recordings = write_recordings(
            write_recording, jobs, desc="INTERACTION", num_workers=num_workers, progress=progress
        )
        cases = {}
        for index in sorted(set(scenario_of)):
            scenario = SCENARIOS[index][0]
            tables = {split: [] for split in CASE_FOLDERS}
            for r in recordings:
                if r["scenario"] == scenario:
                    for split in tables:
                        tables[split] += r["cases"][split]
            cases[scenario] = _write_case_files(out, scenario, tables)
        for r in recordings:
            del r["cases"]
        return write_generation_summary(out, "interaction", seed, duration_s, recordings, start, maps=maps, cases=cases)
