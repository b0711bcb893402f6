"""Build and run a synthetic culture in SUMO and read it back as a canonical dataset.

The road is a straight highway along +x built with netconvert from plain XML:
an unobserved ``entry`` edge (x < 0, where vehicles are inserted and settle), the observed
``main`` edge (0 <= x <= road.length) and a downstream section that is either plain
(``none``), loses its rightmost lanes (``lane_drop``), is slow (``slow_zone``) or takes an
on-ramp with an acceleration lane (``on_ramp``): the bottlenecks make the queues that dense
and congested cultures need, and they spill back into the observed edge. Vehicles are Poisson
arrivals drawn from one vTypeDistribution holding a car and a truck vType per driver type (IDM
car following, SL2015 sublane lane changing, so lateral motion is continuous). FCD is recorded
at every simulation step after the warm-up (the road starts empty) and only on ``main``.
"""

from __future__ import annotations

import tempfile
import xml.sax.saxutils as su
from pathlib import Path

from dlirl.data.dataset import Dataset
from dlirl.data.formats.sumo_fcd import SumoRoad, read_sumo_fcd
from dlirl.synth.preset import CulturePreset, load_preset
from dlirl.synth.sumo import run_tool

OBSERVED_EDGE = "main"
EXIT_LENGTH = 200.0  # m of plain road after the bottleneck, so vehicles leave smoothly
FCD_ATTRIBUTES = "x,y,angle,type,speed,lane,acceleration,accelerationLat,posLat,speedLat"
HIGHD_STEP = 0.04  # s: highD's 25 Hz
BOTTLENECK_EDGES = ("narrow", "merge", "slow")  # run at road.bottleneck_speed
ROUTES = {"none": "entry main exit", "lane_drop": "entry main narrow exit",
          "on_ramp": "entry main merge exit", "slow_zone": "entry main slow exit"}
#: A vehicle stuck this long (s; e.g. at a lane end in a jam) is teleported on by SUMO. It is
#: then moved to a later edge, off the observed road, so a track ends instead of jumping.
TELEPORT_AFTER = 120.0


def _attr(**kw: object) -> str:
    return " ".join(f"{k}={su.quoteattr(str(v))}" for k, v in kw.items())


def _fmt(v: float) -> str:
    return f"{v:.6g}"


def write_network_sources(preset: CulturePreset, folder: Path) -> tuple[Path, Path, Path]:
    """Plain-XML nodes, edges and connections of the preset's road."""
    r = preset.road
    n, w, L = int(r["lanes"]), float(r["lane_width"]), float(r["length"])
    bl, v = float(r["bottleneck_length"]), float(r["speed_limit"])
    kind = r["bottleneck"]
    nodes = [("entry0", -float(r["entry_length"]), 0.0), ("obs0", 0.0, 0.0), ("obs1", L, 0.0)]
    edges = [("entry", "entry0", "obs0", n), ("main", "obs0", "obs1", n)]
    cons: list[tuple[str, str, int, int]] = []
    if kind == "none":
        nodes.append(("end", L + EXIT_LENGTH, 0.0))
        edges.append(("exit", "obs1", "end", n))
    elif kind == "slow_zone":  # same lanes, lower speed (a work zone): less capacity
        nodes += [("slow1", L + bl, 0.0), ("end", L + bl + EXIT_LENGTH, 0.0)]
        edges += [("slow", "obs1", "slow1", n), ("exit", "slow1", "end", n)]
    elif kind == "lane_drop":
        m = int(r["bottleneck_lanes"])
        nodes += [("drop1", L + bl, 0.0), ("end", L + bl + EXIT_LENGTH, 0.0)]
        edges += [("narrow", "obs1", "drop1", m), ("exit", "drop1", "end", m)]
        # the n - m rightmost lanes end at obs1: their vehicles must merge left before it
        cons += [("main", "narrow", i, i - (n - m)) for i in range(n - m, n)]
        cons += [("narrow", "exit", i, i) for i in range(m)]
    else:  # on_ramp: a one-lane ramp joins an acceleration lane that ends after bl metres
        # the ramp runs parallel to the main road, right beside it, so the junction stays small
        nodes += [("ramp0", L - 300.0, -n * w), ("merge1", L + bl, 0.0),
                  ("end", L + bl + EXIT_LENGTH, 0.0)]
        edges += [("ramp", "ramp0", "obs1", 1), ("merge", "obs1", "merge1", n + 1),
                  ("exit", "merge1", "end", n)]
        cons += [("main", "merge", i, i + 1) for i in range(n)]
        cons += [("ramp", "merge", 0, 0)]
        cons += [("merge", "exit", i, i - 1) for i in range(1, n + 1)]
    nod = folder / "road.nod.xml"
    nod.write_text("<nodes>\n" + "".join(
        f"  <node {_attr(id=i, x=_fmt(x), y=_fmt(y), type='priority')}/>\n" for i, x, y in nodes)
        + "</nodes>\n")
    banned = n - int(r["truck_lanes"])  # leftmost lanes closed to trucks

    slow = float(r["bottleneck_speed"])

    def edge_xml(i: str, a: str, b: str, k: int) -> str:
        speed = slow if i in BOTTLENECK_EDGES else v
        head = f"  <edge {_attr(id=i, **{'from': a}, to=b, numLanes=k, speed=_fmt(speed), width=_fmt(w))}"
        if i == "ramp":
            shape = f"{_fmt(L - 300.0)},{_fmt(-n * w)} {_fmt(L)},{_fmt(-n * w)}"
            return head + f" shape={su.quoteattr(shape)}/>\n"
        if banned <= 0:
            return head + "/>\n"
        lanes = "".join(f"    <lane {_attr(index=j, disallow='truck')}/>\n"
                        for j in range(max(k - banned, 1), k))
        return head + ">\n" + lanes + "  </edge>\n"

    edg = folder / "road.edg.xml"
    edg.write_text("<edges>\n" + "".join(edge_xml(*e) for e in edges) + "</edges>\n")
    con = folder / "road.con.xml"
    con.write_text("<connections>\n" + "".join(
        f"  <connection {_attr(**{'from': a}, to=b, fromLane=i, toLane=j)}/>\n"
        for a, b, i, j in cons) + "</connections>\n")
    return nod, edg, con


def write_routes(preset: CulturePreset, folder: Path, end: float) -> Path:
    """vTypes (a car and a truck per driver type, in one vTypeDistribution) and the flows."""
    trucks, cars = preset.trucks, preset.cars
    ts = float(preset.demand["truck_share"])
    lines = ["<routes>", '  <vTypeDistribution id="traffic">']
    for d in preset.drivers:
        for kind, share in (("car", 1.0 - ts), ("truck", ts)):
            if share <= 0.0 or d.share <= 0.0:
                continue
            params: dict[str, object] = {k: _fmt(x) for k, x in d.params.items()}
            if kind == "truck":
                params.update({k: _fmt(x) for k, x in trucks.items()})
                vclass = "truck"
            else:
                params.update({k: _fmt(x) for k, x in cars.items()})
                vclass = "passenger"
            attrs = _attr(id=f"{d.name}_{kind}", vClass=vclass, carFollowModel="IDM",
                          laneChangeModel="SL2015", latAlignment="center",
                          probability=_fmt(d.share * share), **params)
            lines.append(f"    <vType {attrs}>")
            lines.append(f'      <param key="driverType" value={su.quoteattr(d.name)}/>')
            lines.append("    </vType>")
    lines.append("  </vTypeDistribution>")
    exit_route = ROUTES[preset.road["bottleneck"]]
    lines.append(f'  <route id="through" edges="{exit_route}"/>')
    rate = float(preset.demand["vehicles_per_hour"]) / 3600.0
    lines.append(f"  <flow {_attr(id='through', type='traffic', route='through', begin=0, end=_fmt(end), period=f'exp({rate:.9g})', departLane='random', departSpeed='max', departPos='base')}/>")
    ramp = float(preset.road["ramp_vehicles_per_hour"])
    if preset.road["bottleneck"] == "on_ramp" and ramp > 0:
        lines.append('  <route id="ramp" edges="ramp merge exit"/>')
        lines.append(f"  <flow {_attr(id='ramp', type='traffic', route='ramp', begin=0, end=_fmt(end), period=f'exp({ramp / 3600.0:.9g})', departLane='best', departSpeed='max', departPos='base')}/>")
    lines.append("</routes>")
    path = folder / "routes.rou.xml"
    path.write_text("\n".join(lines) + "\n")
    return path


def observed_road(preset: CulturePreset, recording_id: str) -> SumoRoad:
    """The observed edge as the FCD reader needs it: spread 'right' puts SUMO's lanes below
    the edge line y = 0, so the markings are 0, -w, ..., -n w (left to right)."""
    n, w = int(preset.road["lanes"]), float(preset.road["lane_width"])
    return SumoRoad(lane_boundaries=tuple(-k * w for k in range(n + 1)),
                    road_length=float(preset.road["length"]), x_start=0.0,
                    speed_limit=float(preset.road["speed_limit"]), edges=(OBSERVED_EDGE,),
                    recording_id=recording_id)


def synthesize(
    culture: str | Path | CulturePreset,
    minutes: float,
    seed: int,
    *,
    progress: bool = True,
    step_length: float | None = None,
    workdir: str | Path | None = None,
) -> Dataset:
    """Simulate ``minutes`` of observed traffic (after the preset's warm-up) of a culture
    preset (name or TOML path) with SUMO's seed ``seed`` and return the canonical dataset.

    The same preset, minutes, seed and step give the same dataset. ``step_length`` overrides
    the preset's step (s; the FCD rate is 1/step). ``workdir`` keeps SUMO's files there for
    inspection (default: a temporary folder, removed afterwards).
    """
    from dlirl.errors import ConfigError

    preset = culture if isinstance(culture, CulturePreset) else load_preset(culture)
    minutes = float(minutes)
    if not (minutes > 0) or minutes > 24 * 60:
        raise ConfigError(f"--minutes must be in (0, 1440], got {minutes!r}")
    if seed < 0 or seed >= 2**31:
        raise ConfigError(f"--seed must be in [0, 2^31), got {seed!r}")
    dt = float(step_length if step_length is not None else preset.sim["step_length"])
    warmup = float(preset.sim["warmup"])
    end = warmup + 60.0 * float(minutes)
    if workdir is not None:
        Path(workdir).mkdir(parents=True, exist_ok=True)
        return _run(preset, Path(workdir), seed, dt, warmup, end, progress)
    with tempfile.TemporaryDirectory(prefix="dlirl-synth-") as tmp:
        return _run(preset, Path(tmp), seed, dt, warmup, end, progress)


def _run(preset: CulturePreset, folder: Path, seed: int, dt: float, warmup: float,
         end: float, progress: bool) -> Dataset:
    nod, edg, con = write_network_sources(preset, folder)
    run_tool("netconvert", ["--node-files", nod.name, "--edge-files", edg.name,
                            "--connection-files", con.name, "--output-file", "road.net.xml",
                            "--offset.disable-normalization", "true", "--no-turnarounds", "true",
                            "--no-warnings", "true"], cwd=folder)
    routes = write_routes(preset, folder, end)
    (folder / "observed.txt").write_text(f"edge:{OBSERVED_EDGE}\n")
    args = ["--net-file", "road.net.xml", "--route-files", routes.name,
            "--begin", "0", "--end", _fmt(end), "--step-length", _fmt(dt),
            "--lateral-resolution", _fmt(float(preset.sim["lateral_resolution"])),
            "--seed", str((seed + preset.seed_offset) % 2**31), "--time-to-teleport", _fmt(TELEPORT_AFTER), "--collision.action", "warn",
            "--fcd-output", "fcd.csv", "--fcd-output.attributes", FCD_ATTRIBUTES,
            "--fcd-output.filter-edges.input-file", "observed.txt",
            "--fcd-output.skip-empty", "true", "--device.fcd.begin", _fmt(warmup),
            "--precision", "4", "--no-warnings", "true", "--duration-log.disable", "true",
            "--step-log.period", str(max(1, round(10.0 / dt)))]
    if progress:
        from tqdm import tqdm

        with tqdm(total=round(end), unit="sim s", desc=f"sumo {preset.name}", leave=False) as bar:
            def on_step(t: float) -> None:
                bar.update(max(0, min(round(t), round(end)) - bar.n))

            run_tool("sumo", args, cwd=folder, on_step=on_step)
    else:
        run_tool("sumo", args, cwd=folder)
    recording = preset.name
    ds = read_sumo_fcd(folder / "fcd.csv", culture=preset.name,
                       road=observed_road(preset, recording), vtypes=routes)
    ds = _after_warmup(ds, warmup, dt)
    ds.meta.extra.update({
        "generator": "dlirl synth (SUMO, IDM + SL2015)",
        "preset": preset.name, "preset_source": Path(preset.source).name, "seed": seed,
        "sumo_seed": (seed + preset.seed_offset) % 2**31,
        "minutes": (end - warmup) / 60.0, "warmup_s": warmup, "step_length_s": dt,
    })
    return ds


def _after_warmup(ds: Dataset, warmup: float, dt: float) -> Dataset:
    """Rows from the end of the warm-up on, with time and frames counted from there."""
    ds = ds.filter(t_min=warmup - 0.5 * dt)
    shift = round(warmup / dt)
    ds.tracks["frame"] = ds.tracks["frame"].to_numpy() - shift
    ds.tracks["t"] = ds.tracks["frame"].to_numpy() * dt
    return ds
