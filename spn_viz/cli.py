"""The `spn-viz` command line."""

from __future__ import annotations

import json
import os
import sys
from pathlib import Path
from typing import Annotated

import typer

from core.errors import SceneError, SpnVizError

# click's own help (rich_markup_mode=None): paragraphs rewrapped to the terminal, flags
# without a value placeholder; each command's short help a whole sentence of its own
app = typer.Typer(
    help="spn-viz: see why SafePathNet planned what it did.\n\nAn error prints one line; "
    "add --debug anywhere on the command line for its traceback.",
    no_args_is_help=True,
    pretty_exceptions_enable=False,
    add_completion=False,
    rich_markup_mode=None,
)
PLANNER_HELP = (
    "pretrained (SafePathNet, shipped), a .safetensors checkpoint, an installed planner "
    "(idm: the rule-based baseline) or module:factory / file.py:factory"
)
CheckpointOpt = Annotated[
    str | None, typer.Option("--planner", "--checkpoint", metavar="PLANNER", help=PLANNER_HELP)
]
ModeOpt = Annotated[
    str, typer.Option("--mode", help="closed_loop | closed_loop_reactive | open_loop")
]
BackendOpt = Annotated[
    str | None,
    typer.Option(
        "--backend",
        help="what runs the network: auto (ONNX Runtime when installed, else torch) | onnx | "
        "torch (default $SPN_VIZ_BACKEND or auto)",
    ),
]
ExecutorOpt = Annotated[
    str,
    typer.Option(
        "--executor", help="processes (--jobs on this machine) or ray (pip install -e .[ray])"
    ),
]
AddressOpt = Annotated[
    str | None,
    typer.Option(
        "--address", help="with --executor ray: a cluster's address (default: a local Ray)"
    ),
]


def _check_executor(executor: str, address: str | None) -> None:
    if executor not in ("processes", "ray"):
        raise SpnVizError(f"--executor {executor}: unknown (known: processes, ray)")
    if address is not None and executor != "ray":
        raise SpnVizError("--address: only with --executor ray")


PolicyOpt = Annotated[
    str,
    typer.Option(
        "--policy",
        help="mincostcc[:ALPHA[:MARGIN]] | mincostcc-agents[:ALPHA[:MARGIN]] (the paper's agents-only check) | mincostcc-lights[:ALPHA[:MARGIN]] (a red light's stop line a wall too) | mincost | fixed:K",
    ),
]

scenes_app = typer.Typer(
    help="Inspect, export and generate scenes.", no_args_is_help=True, rich_markup_mode=None
)

try:  # typer >= 0.22 carries its own click
    from typer._click.exceptions import ClickException, NoArgsIsHelpError
except ImportError:  # pragma: no cover - older typer on click
    from click.exceptions import ClickException, NoArgsIsHelpError


def use_backend(backend: str | None) -> None:
    """`--backend`: checked, then the default of this process and of its workers."""
    from core.backend import BACKENDS

    if backend is None:
        return
    if backend not in BACKENDS:
        raise SpnVizError(f"--backend: unknown backend {backend!r} (known: {', '.join(BACKENDS)})")
    os.environ["SPN_VIZ_BACKEND"] = backend


def check_port(port: int, option: str) -> int:
    """A TCP port a server can bind: 1..65535."""
    if not 1 <= port <= 65535:
        raise SpnVizError(f"{option} {port}: a port must be in 1..65535")
    return port


def check_host(host: str) -> str:
    """An address to bind: an IP literal, or a name that resolves within a few seconds."""
    import ipaddress
    import re
    import socket
    import threading

    from core.limits import HOST_RESOLVE_TIMEOUT_S

    try:
        ipaddress.ip_address(host)
        return host
    except ValueError:
        pass
    if re.fullmatch(r"[0-9.]+", host):
        raise SpnVizError(f"--host {host}: not a valid IPv4 address")
    if not re.fullmatch(r"[A-Za-z0-9]([A-Za-z0-9.-]{0,252})", host):
        raise SpnVizError(f"--host {host!r}: not an IP address or a host name")
    found: list = []

    def resolve():
        try:
            found.append(socket.getaddrinfo(host, None, type=socket.SOCK_STREAM))
        except OSError as e:
            found.append(e)

    t = threading.Thread(target=resolve, daemon=True)
    t.start()
    t.join(HOST_RESOLVE_TIMEOUT_S)
    if not found:
        raise SpnVizError(
            f"--host {host}: did not resolve within {HOST_RESOLVE_TIMEOUT_S:g} s; give an IP address"
        )
    if isinstance(found[0], OSError):
        raise SpnVizError(f"--host {host}: does not resolve ({found[0]})")
    return host


app.add_typer(scenes_app, name="scenes")


def parse_seeds(spec: str, limit: int | None = None, what: str = "scenes") -> range:
    """`A..B` -> range(A, B) (B excluded); a single `A` -> range(A, A + 1); more than
    `limit` seeds is refused (default `limits.MAX_EVAL_SCENES`)."""
    from core import limits
    from core.sources import parse_seed

    limit = limits.MAX_EVAL_SCENES if limit is None else limit

    a, sep, b = spec.partition("..")
    try:
        lo = parse_seed(a, spec)
        hi = parse_seed(b, spec) if sep else lo + 1
    except SceneError:
        raise SceneError(f"{spec}: seeds must read A..B (ASCII digits, B excluded) or A") from None
    if hi <= lo:
        raise SceneError(f"{spec}: need 0 <= A < B")
    if hi - lo > limit:
        raise SceneError(f"{spec}: {hi - lo} {what}, more than {limit}")
    return range(lo, hi)


@scenes_app.command("inspect")
def scenes_inspect(
    uri: Annotated[str, typer.Argument(help="synth:SEED[?family=NAME] or a .mcap scene log")],
    as_json: Annotated[bool, typer.Option("--json", help="Print one JSON object.")] = False,
) -> None:
    """Load and validate a scene, then print a summary."""
    from core import load_scene
    from core.summary import summarize

    info = summarize(load_scene(uri))
    if as_json:
        print(json.dumps(info))
        return
    width = max(len(k) for k in info)
    for k, v in info.items():
        if isinstance(v, dict):
            v = ", ".join(f"{n}={c}" for n, c in v.items() if c)
        print(f"{k:<{width}}  {v}")


@scenes_app.command("export")
def scenes_export(
    uri: Annotated[str, typer.Argument(help="the scene to export")],
    out: Annotated[Path, typer.Option("--out", help="FILE.mcap to write")],
) -> None:
    """Write a scene as an MCAP scene log."""
    from core import load_scene
    from core.fileio import check_writable
    from core.scene_log import write_scene

    check_writable(out)
    path = write_scene(load_scene(uri), out)
    print(f"wrote {path}")


@scenes_app.command("generate")
def scenes_generate(
    seeds: Annotated[str, typer.Option("--seeds", help="A..B: seeds A to B-1")],
    out: Annotated[Path, typer.Option("--out", help="directory for the .mcap files")],
    family: Annotated[str | None, typer.Option("--family", help="one family for all seeds")] = None,
) -> None:
    """Generate synthetic scenes into a directory of MCAP scene logs."""
    from tqdm import tqdm

    from core.fileio import output_dir, output_file
    from core.scene_log import write_scene
    from core.synth import ALL_FAMILIES, generate

    if family is not None and family not in ALL_FAMILIES:
        raise SceneError(f"--family {family}: unknown family (known: {', '.join(ALL_FAMILIES)})")
    from core.limits import MAX_GENERATE_SCENES

    try:
        todo = parse_seeds(seeds, MAX_GENERATE_SCENES)
    except SceneError as e:
        raise SceneError(f"--seeds {e}") from None
    output_dir(out)
    for seed in tqdm(todo, desc="scenes", unit="scene"):
        scene = generate(seed, family)
        write_scene(scene, output_file(out, scene.id, ".mcap"))
    print(f"wrote {len(todo)} scenes to {out}")


@scenes_app.command("families", short_help="List the synthetic scene families.")
def scenes_families() -> None:
    """List the synthetic scene families (synth:SEED uses family SEED % 8; the others by
    name only: synth:SEED?family=NAME)."""
    from core.synth import DESCRIPTIONS, FAMILIES

    for i, (name, text) in enumerate(DESCRIPTIONS.items()):
        print(f"{i if name in FAMILIES else '-'}  {name:<25} {text}")


def parse_synth_range(spec: str, limit: int | None = None) -> tuple[int, int]:
    """`synth:A..B` -> (A, B); at most `limit` scenes (default: training's,
    `limits.MAX_TRAIN_SCENES`)."""
    from core.limits import MAX_TRAIN_SCENES

    scheme, _, rest = spec.partition(":")
    if scheme != "synth":
        raise SceneError(f"{spec}: training scenes must read synth:A..B")
    try:
        r = parse_seeds(rest, MAX_TRAIN_SCENES if limit is None else limit)
    except SceneError as e:
        raise SceneError(f"{spec}: {str(e).partition(': ')[2]}") from None
    return r.start, r.stop


@app.command("train", short_help="Train SafePathNet on synthetic scenes.")
def train_cmd(
    out: Annotated[Path, typer.Option("--out", help="directory for checkpoints")],
    scenes: Annotated[
        str, typer.Option("--scenes", help="synth:A..B (B excluded) training seeds")
    ] = "synth:0..800",
    val_scenes: Annotated[
        str, typer.Option("--val-scenes", help="synth:A..B (B excluded) validation seeds")
    ] = "synth:100000..100040",
    config: Annotated[
        str, typer.Option("--config", help="model config: small, paper, ...")
    ] = "small",
    epochs: Annotated[int, typer.Option("--epochs")] = 10,
    batch_size: Annotated[int, typer.Option("--batch-size", help="per process")] = 64,
    lr: Annotated[float, typer.Option("--lr")] = 1e-3,
    seed: Annotated[int, typer.Option("--seed")] = 0,
    no_perturb: Annotated[
        bool, typer.Option("--no-perturb", help="no SafetyNet perturbations")
    ] = False,
    fresh: Annotated[bool, typer.Option("--fresh", help="ignore a checkpoint in --out")] = False,
    init: Annotated[
        str | None, typer.Option("--init", help="fine-tune from this checkpoint")
    ] = None,
    perturb_speed: Annotated[
        float, typer.Option("--perturb-speed", help="speed perturbation (fraction)")
    ] = 0.3,
    perturb_longitudinal: Annotated[float, typer.Option("--perturb-longitudinal", help="m")] = 3.0,
    perturb_probability: Annotated[
        float,
        typer.Option("--perturb-probability", help="fraction of samples with a pose perturbation"),
    ] = 0.5,
    accel_probability: Annotated[
        float,
        typer.Option("--accel-probability", help="fraction of samples with acceleration noise"),
    ] = 1.0,
    relax_wta: Annotated[
        float,
        typer.Option(
            "--relax-wta",
            help="relaxed winner-takes-all for the plans: every plan's imitation weighs "
            "this much in all (0: the paper's hard WTA)",
        ),
    ] = 0.0,
    min_winner_share: Annotated[
        float,
        typer.Option(
            "--min-winner-share",
            help="load balancing: on each batch's samples at the log's own state every "
            "expert wins at least this share (an exact assignment; 0: off)",
        ),
    ] = 0.0,
    lateral_weight: Annotated[
        float,
        typer.Option(
            "--lateral-weight",
            help="weight of the plans' lateral error in the imitation loss (1: plain L1)",
        ),
    ] = 1.0,
    dagger: Annotated[
        str | None,
        typer.Option(
            "--dagger",
            help="DAgger round: roll this checkpoint out closed loop on --dagger-scenes and "
            "add the states it reaches, labelled by the log, to every epoch",
        ),
    ] = None,
    dagger_also: Annotated[
        list[Path] | None,
        typer.Option(
            "--dagger-also",
            metavar="STATES",
            help="with --dagger: an earlier round's dagger_states.npz (a training run's "
            "folder holds one), added to this round's states and labelled as they are "
            "(DAgger's aggregation; repeatable)",
        ),
    ] = None,
    dagger_scenes: Annotated[
        str,
        typer.Option(
            "--dagger-scenes",
            help="synth:A..B (B excluded) scenes for the --dagger rollouts; comma separated, "
            "synth:A..B?family=F for scenes of --family-scenes F:...",
        ),
    ] = "synth:0..300",
    dagger_policy: Annotated[
        str | None,
        typer.Option(
            "--dagger-policy",
            help="the policy the --dagger rollouts drive (default: the shipped recipe's, "
            "MinCostCC with the exact check)",
        ),
    ] = None,
    dagger_retime: Annotated[
        bool,
        typer.Option(
            "--dagger-retime",
            help="also label the --dagger states far behind the log on its path: drive on "
            "along it toward the log's speeds (acceleration bounded), where that is safe now",
        ),
    ] = False,
    dagger_safe: Annotated[
        bool,
        typer.Option(
            "--dagger-safe",
            help="label the --dagger states near the log only by drives that are safe in the "
            "log's world: rejoining it, else along its path at the SDV's pace, else braking "
            "to a stop, else no sample",
        ),
    ] = False,
    dagger_clearance: Annotated[
        float,
        typer.Option(
            "--dagger-clearance",
            help="with --dagger-safe: where the log's own drive keeps this clearance (m) to "
            "every logged agent and obstacle, a label must keep it too (rejoining the log "
            "sooner, down to 1 s, to keep it); 0: off",
        ),
    ] = 0.0,
    dagger_hold: Annotated[
        bool,
        typer.Option(
            "--dagger-hold",
            help="with --dagger-safe: a light's stop line counts as crossed where the SDV's "
            "front crosses it, and a state no other label is safe for is labelled by a drive "
            "that stops short of a light that is not green (braking up to 6 m/s^2), if any",
        ),
    ] = False,
    dagger_leave: Annotated[
        bool,
        typer.Option(
            "--dagger-leave",
            help="with --dagger-retime: a state standing where the log stood (a stop sign, a "
            "queue) drives on at the speeds the log left that place with, not a replay of "
            "the wait the SDV standing there has already waited",
        ),
    ] = False,
    dagger_ahead: Annotated[
        bool,
        typer.Option(
            "--dagger-ahead",
            help="with --dagger-retime and --dagger-safe: a state 1 m or more ahead of the log "
            "along its path drives on along the log's path at the log's pace from now, "
            "keeping its lead, where that is safe, before the rejoin (which gives it back)",
        ),
    ] = False,
    dagger_ahead_keep: Annotated[
        bool,
        typer.Option(
            "--dagger-ahead-keep",
            help="with --dagger-ahead: its label does not slow below the SDV's speed for a log "
            "that is slower now but as fast later in the horizon (one pulling away from a "
            "stand the SDV has passed)",
        ),
    ] = False,
    dagger_brake: Annotated[
        bool,
        typer.Option(
            "--dagger-brake",
            help="with --dagger-safe: a state no other label is safe for, near the log or "
            "far behind it, is labelled by braking to a stop on its heading (4 m/s^2, else "
            "6), where that hits nothing",
        ),
    ] = False,
    dagger_brake_moving: Annotated[
        bool,
        typer.Option(
            "--dagger-brake-moving",
            help="with --dagger-brake: a brake label only where the drive on would first "
            "come to a road user that moves in the log (or to a light), not to a vehicle "
            "parked all along or a static obstacle",
        ),
    ] = False,
    dagger_real: Annotated[
        bool,
        typer.Option(
            "--dagger-real",
            help="the DAgger rollouts drive every --real-scene too: its closed-loop states "
            "(every 0.2 s, weighted as its frames) labelled by its log as the synthetic ones",
        ),
    ] = False,
    route_lights: Annotated[
        bool,
        typer.Option(
            "--route-lights",
            help="the route's pieces carry the light of each stop line they pass, the SDV's own "
            "light on its own way (core.features.route_light_rows; the checkpoint keeps it)",
        ),
    ] = False,
    realism: Annotated[
        bool,
        typer.Option(
            "--realism",
            help="domain randomisation toward real logs: every synthetic scene slowed, "
            "cluttered with standing objects of every kind and tracker-noised afresh each "
            "epoch (core.augment)",
        ),
    ] = False,
    bystanders: Annotated[
        float,
        typer.Option(
            "--bystanders",
            metavar="P",
            help="the probability that a synthetic scene, drawn afresh each epoch, gets groups "
            "of pedestrians standing 2-8 m beside the SDV's path who never cross it, as real "
            "logs hold them (core.augment.bystanders; with or without --realism)",
        ),
    ] = 0.0,
    real_scenes: Annotated[
        list[str] | None,
        typer.Option(
            "--real-scene",
            help="a real scene URI to train on beside the synthetic ones (repeatable)",
        ),
    ] = None,
    real_repeat: Annotated[
        int, typer.Option("--real-repeat", help="samples per frame of each --real-scene an epoch")
    ] = 10,
    family_scenes: Annotated[
        list[str] | None,
        typer.Option(
            "--family-scenes",
            metavar="NAME:A..B",
            help="also train on synth:SEED?family=NAME for SEED in A..B (B excluded), e.g. "
            "parking_lot:0..100 (repeatable)",
        ),
    ] = None,
) -> None:
    """Train SafePathNet on synthetic scenes (resumes from --out/last.safetensors)."""
    import math

    from core.fileio import output_dir
    from core.model import get_config
    from core.training import TrainConfig, train

    if epochs < 1:
        raise SpnVizError(f"--epochs {epochs}: must be at least 1")
    if batch_size < 1:
        raise SpnVizError(f"--batch-size {batch_size}: must be at least 1")
    if not (math.isfinite(lr) and 0 < lr <= 1):
        raise SpnVizError(f"--lr {lr}: must be a finite number in (0, 1]")
    for name, v in (
        ("--perturb-speed", perturb_speed),
        ("--perturb-longitudinal", perturb_longitudinal),
    ):
        if not (math.isfinite(v) and 0 <= v <= 10):
            raise SpnVizError(f"{name} {v}: must be a finite number in [0, 10]")
    for name, v in (
        ("--perturb-probability", perturb_probability),
        ("--accel-probability", accel_probability),
        ("--relax-wta", relax_wta),
    ):
        if not (math.isfinite(v) and 0 <= v <= 1):
            raise SpnVizError(f"{name} {v}: must be a finite number in [0, 1]")
    if not (math.isfinite(min_winner_share) and 0 <= min_winner_share <= 0.1):
        raise SpnVizError(
            f"--min-winner-share {min_winner_share}: must be a finite number in [0, 0.1]"
        )
    if not (math.isfinite(lateral_weight) and 0 < lateral_weight <= 10):
        raise SpnVizError(f"--lateral-weight {lateral_weight}: must be a finite number in (0, 10]")
    if not 1 <= real_repeat <= 100:
        raise SpnVizError(f"--real-repeat {real_repeat}: must be in 1..100")
    real_scenes = list(real_scenes or [])
    if real_scenes:
        from core.sources import load_scene

        for uri in real_scenes:  # a bad file fails here, before anything is written
            load_scene(uri)
    from core.policy import parse_policy
    from core.training import DEFAULT_DAGGER_POLICY

    dagger_policy = DEFAULT_DAGGER_POLICY if dagger_policy is None else dagger_policy
    if dagger_leave and not dagger_retime:
        raise SpnVizError(
            "--dagger-leave changes --dagger-retime's labels: it needs --dagger-retime"
        )
    if dagger_ahead and not (dagger_retime and dagger_safe):
        raise SpnVizError(
            "--dagger-ahead labels near and far states with --dagger-retime's drive, held to "
            "--dagger-safe's checks: it needs both"
        )
    if dagger_ahead_keep and not dagger_ahead:
        raise SpnVizError(
            "--dagger-ahead-keep changes --dagger-ahead's labels: it needs --dagger-ahead"
        )
    for flag, on in (("--dagger-retime", dagger_retime), ("--dagger-safe", dagger_safe)):
        if on and dagger is None:
            raise SpnVizError(f"{flag} labels DAgger states: it needs --dagger CHECKPOINT")
    if not 0.0 <= dagger_clearance <= 2.0:  # (NaN fails this too)
        raise SpnVizError(f"--dagger-clearance {dagger_clearance}: must be in 0..2 m")
    if dagger_clearance > 0 and not dagger_safe:
        raise SpnVizError("--dagger-clearance holds --dagger-safe's labels: it needs --dagger-safe")
    if dagger_hold and not dagger_safe:
        raise SpnVizError("--dagger-hold labels as --dagger-safe does: it needs --dagger-safe")
    if dagger_brake and not dagger_safe:
        raise SpnVizError("--dagger-brake labels as --dagger-safe does: it needs --dagger-safe")
    if dagger_brake_moving and not dagger_brake:
        raise SpnVizError("--dagger-brake-moving keeps some brake labels: it needs --dagger-brake")
    if dagger_real and (dagger is None or not real_scenes):
        raise SpnVizError(
            "--dagger-real drives the real scenes: it needs --dagger and --real-scene"
        )
    parse_policy(dagger_policy)  # a bad name fails here, before anything is written
    realism_cfg = _realism(realism, bystanders)
    dagger_also = list(dagger_also or [])
    if dagger_also:
        from core.training import read_states

        if dagger is None:
            raise SpnVizError("--dagger-also adds to a DAgger round: it needs --dagger CHECKPOINT")
        for path in dagger_also:  # a bad file fails here, before anything is written
            read_states(path)
    seeds_r, val_r = parse_synth_range(scenes), parse_synth_range(val_scenes)
    named = tuple(_family_range(spec) for spec in family_scenes or [])
    dagger_pairs = [] if dagger is None else _dagger_scenes(dagger_scenes, seeds_r, named)
    from core.training import check_run_folder

    check_run_folder(out)
    output_dir(out)
    try:
        get_config(config)
    except ValueError as e:
        raise SpnVizError(f"--config {config}: {e}") from None
    from dataclasses import replace

    from core.loss import LossConfig
    from core.training import PerturbConfig

    if init is not None:
        _checkpoint_arg(init)
    states = None
    if dagger is not None:
        from core.checkpoint import PRETRAINED

        ck = _checkpoint_arg(dagger) or str(PRETRAINED)
        policy = str(parse_policy(dagger_policy, _num_plans(ck)))
        real = tuple(real_scenes) if dagger_real else ()
        states = _dagger_states(ck, dagger_pairs, policy, out, fresh, real)
    perturb = (
        None
        if no_perturb
        else replace(
            PerturbConfig(),
            speed=perturb_speed,
            longitudinal=perturb_longitudinal,
            probability=perturb_probability,
            accel_probability=accel_probability,
        )
    )
    cfg = TrainConfig(
        init=init,
        seeds=seeds_r,
        val_seeds=val_r,
        config=config,
        epochs=epochs,
        batch_size=batch_size,
        lr=lr,
        seed=seed,
        perturb=perturb,
        dagger=None if states is None else str(states),
        dagger_also=tuple(str(p) for p in dagger_also),
        dagger_retime=dagger_retime,
        dagger_safe=dagger_safe,
        dagger_clearance=dagger_clearance,
        dagger_hold=dagger_hold,
        dagger_leave=dagger_leave,
        dagger_ahead=dagger_ahead,
        dagger_ahead_keep=dagger_ahead_keep,
        dagger_brake=dagger_brake,
        dagger_brake_moving=dagger_brake_moving,
        realism=realism_cfg,
        features=replace(TrainConfig().features, route_lights=route_lights),
        real_scenes=tuple(real_scenes),
        real_repeat=real_repeat,
        family_scenes=named,
        loss=replace(
            LossConfig(),
            relax_sdv=relax_wta,
            min_winner_share=min_winner_share,
            lateral_weight_sdv=lateral_weight,
        ),
    )
    train(cfg, out, resume=not fresh)


def _realism(realism: bool, bystanders: float):
    """`--realism` and `--bystanders` as a `RealismConfig` (None: neither)."""
    from dataclasses import replace

    from core.augment import RealismConfig

    if not 0.0 <= bystanders <= 1.0:
        raise SpnVizError(f"--bystanders {bystanders}: a probability, in [0, 1]")
    if not realism and not bystanders:
        return None
    off = {"warp_probability": 0.0, "noise_probability": 0.0, "clutter_probability": 0.0}
    base = RealismConfig() if realism else RealismConfig(**off)
    return replace(base, bystander_probability=bystanders)


def _dagger_scenes(
    spec: str, seeds: tuple[int, int], named: tuple[tuple[str, int, int], ...]
) -> list[tuple[int, str | None]]:
    """`--dagger-scenes` (comma separated `synth:A..B` and `synth:A..B?family=F`) as (seed,
    family) pairs, each a training scene: `--scenes` holds the first kind, a `--family-scenes
    F:...` range the second (the states of a scene not trained on would have no label)."""
    from core.limits import MAX_TRAIN_SCENES

    pairs: list[tuple[int, str | None]] = []
    for part in (p.strip() for p in spec.split(",")):
        rng, _, query = part.partition("?")
        lo, hi = parse_synth_range(rng)
        fam = None
        if query:
            key, eq, fam = query.partition("=")
            if key != "family" or not eq or not fam:
                raise SpnVizError(f"--dagger-scenes {part}: expected synth:A..B?family=NAME")
            if not any(f == fam and a <= lo and hi <= b for f, a, b in named):
                raise SpnVizError(
                    f"--dagger-scenes {part}: not among the training scenes (give "
                    f"--family-scenes {fam}:A..B holding {lo}..{hi})"
                )
        elif not (seeds[0] <= lo and hi <= seeds[1]):
            raise SpnVizError(
                f"--dagger-scenes {part}: not among the training scenes (--scenes "
                f"synth:{seeds[0]}..{seeds[1]})"
            )
        pairs += [(s, fam) for s in range(lo, hi)]
    if len(pairs) > MAX_TRAIN_SCENES:
        raise SpnVizError(
            f"--dagger-scenes {spec}: {len(pairs)} scenes, more than {MAX_TRAIN_SCENES}"
        )
    return pairs


def _family_range(spec: str) -> tuple[str, int, int]:
    """`NAME:A..B` -> (NAME, A, B) for `--family-scenes`, or a one-line error."""
    from core.limits import MAX_GENERATE_SCENES
    from core.synth import ALL_FAMILIES

    name, sep, seeds = spec.partition(":")
    if not sep or name not in ALL_FAMILIES:
        raise SpnVizError(
            f"--family-scenes {spec}: expected NAME:A..B with NAME one of {', '.join(ALL_FAMILIES)}"
        )
    try:
        r = parse_seeds(seeds, MAX_GENERATE_SCENES)
    except SceneError as e:
        raise SpnVizError(f"--family-scenes {e}") from None
    return name, r.start, r.stop


@app.command("study", short_help="Train and evaluate a study's variants (Table 2, Fig. 3b).")
def study_cmd(
    name: Annotated[str, typer.Argument(help="ablations (Table 2) or scaling (Fig. 3b)")],
    out: Annotated[
        Path, typer.Option("--out", help="checkpoints and per-run results (kept for resuming)")
    ] = Path("runs/studies"),
    docs: Annotated[
        Path, typer.Option("--docs", help="where <study>.md, .png and .json go")
    ] = Path("docs/studies"),
    seeds: Annotated[int, typer.Option("--seeds", help="training seeds per variant")] = 1,
    jobs: Annotated[int, typer.Option("--jobs", help="processes for the closed loop")] = 2,
    executor: Annotated[
        str,
        typer.Option(
            "--executor",
            help="the closed loop on: processes (--jobs) or ray (pip install -e .[ray]); "
            "training runs here",
        ),
    ] = "processes",
    address: AddressOpt = None,
    train_scenes: Annotated[
        str | None,
        typer.Option("--train-scenes", help="synth:A..B, B excluded (100 % of the data)"),
    ] = None,
    epochs: Annotated[
        int | None, typer.Option("--epochs", help="epochs at 100 % of the data")
    ] = None,
    eval_scenes: Annotated[
        str | None,
        typer.Option("--eval-scenes", help="synth:A..B (B excluded) for the closed loop"),
    ] = None,
    open_loop_scenes: Annotated[
        str | None,
        typer.Option("--open-loop-scenes", help="synth:A..B (B excluded) for the open loop"),
    ] = None,
    backend: BackendOpt = None,
) -> None:
    """Train and evaluate a study's variants with one reduced recipe (a rerun skips what is
    done), then write docs/studies/<study>.md with its tables, plot and raw JSON."""
    use_backend(backend)
    import shlex
    from dataclasses import replace

    from core.fileio import output_dir
    from core.limits import MAX_JOBS
    from core.study import STUDIES, Recipe, run_study
    from spn_viz.studies import write_docs

    if name not in STUDIES:
        raise SpnVizError(f"study {name!r}: unknown (known: {', '.join(STUDIES)})")
    if not 1 <= seeds <= 10:
        raise SpnVizError(f"--seeds {seeds}: must be in 1..10")
    if not 1 <= jobs <= MAX_JOBS:
        raise SpnVizError(f"--jobs {jobs}: must be in 1..{MAX_JOBS}")
    if epochs is not None and not 1 <= epochs <= 1000:
        raise SpnVizError(f"--epochs {epochs}: must be in 1..1000")
    _check_executor(executor, address)

    def scenes_of(option: str, spec: str | None) -> tuple[int, int] | None:
        try:
            return None if spec is None else parse_synth_range(spec)
        except SceneError as e:
            raise SpnVizError(f"{option} {spec}: {e}") from None

    changes = {
        "train_scenes": scenes_of("--train-scenes", train_scenes),
        "eval_scenes": scenes_of("--eval-scenes", eval_scenes),
        "open_loop_scenes": scenes_of("--open-loop-scenes", open_loop_scenes),
        "epochs": epochs,
    }
    recipe = replace(Recipe(), **{k: v for k, v in changes.items() if v is not None})
    output_dir(out)
    output_dir(docs)
    result = run_study(
        name, out, recipe, seeds=seeds, jobs=jobs, log=typer.echo, executor=executor,
        address=address,
    )  # fmt: skip
    rng = "synth:{0}..{1}".format  # the exact command, every recipe value spelled out
    args = ["study", name, "--out", str(out), "--docs", str(docs), "--seeds", str(seeds),
            "--train-scenes", rng(*recipe.train_scenes), "--epochs", str(recipe.epochs),
            "--eval-scenes", rng(*recipe.eval_scenes),
            "--open-loop-scenes", rng(*recipe.open_loop_scenes)]  # fmt: skip
    command = "spn-viz " + " ".join(shlex.quote(a) for a in args)
    for path in write_docs(result, docs, command):
        print(f"wrote {path}")


def _dagger_states(
    checkpoint: str,
    scenes: list[tuple[int, str | None]],
    policy: str,
    out: Path,
    fresh: bool,
    real: tuple[str, ...] = (),
) -> Path:
    """`out`/dagger_states.npz: the closed-loop states of `checkpoint` driving `policy` on
    `scenes`, (seed, family) pairs, and the real scenes `real` (kept across resumes unless
    --fresh)."""
    import json

    from tqdm import tqdm

    from core.training import rollout_states

    path = out / "dagger_states.npz"
    if path.exists() and not fresh:
        typer.echo(f"DAgger states: {path} (kept from an earlier run)")
        return path
    with tqdm(total=len(scenes) + len(real), desc="DAgger rollouts") as bar:
        info = rollout_states(
            checkpoint, scenes, path, policy=policy, processes=2, progress=bar, real=real
        )
    typer.echo(f"DAgger states: {path}: {json.dumps(info)}")
    return path


model_app = typer.Typer(
    help="Model and checkpoint information.", no_args_is_help=True, rich_markup_mode=None
)
app.add_typer(model_app, name="model")


@model_app.command("info", short_help="A checkpoint's parameters, config and provenance.")
def model_info(
    checkpoint: CheckpointOpt = None,
    config: Annotated[
        str | None, typer.Option("--config", help="a config name (no checkpoint)")
    ] = None,
    as_json: Annotated[bool, typer.Option("--json")] = False,
) -> None:
    """Parameters, config and provenance of a checkpoint (default: the shipped one)."""
    from core.checkpoint import PRETRAINED, load_model
    from core.model import SafePathNet, get_config, num_parameters

    if config is not None and checkpoint is None:
        try:
            cfg = get_config(config)
        except ValueError as e:
            raise SpnVizError(f"--config {config}: {e}") from None
        model, meta, ck = SafePathNet(cfg), {}, None
    else:
        ck = PRETRAINED if checkpoint in (None, "pretrained") else Path(checkpoint)
        model, meta = load_model(ck, get_config(config) if config else None)
    from core.checkpoint import PRETRAINED_VERSION, provenance

    history = meta.get("history")
    last = history[-1] if isinstance(history, list) and history else None
    shipped = ck is not None and Path(ck) == PRETRAINED
    info = {
        "parameters": num_parameters(model),
        "config": model.cfg.to_dict(),
        "checkpoint": None if ck is None else str(ck),
        "version": PRETRAINED_VERSION if shipped else None,
        "sha256": None if ck is None else provenance(ck)["sha256"],
        "trained_on": meta.get("trained_on"),
        "epoch": meta.get("epoch"),
        "validation": last if isinstance(last, dict) and last else None,
    }
    if as_json:
        print(json.dumps(info))
    else:  # the file's text as text, without control characters
        import shutil
        import textwrap

        from spn_viz.tables import model_lines

        width = max(60, min(120, shutil.get_terminal_size().columns))
        for label, line in model_lines(info, meta, info["version"]):
            print(
                textwrap.fill(
                    line, width, initial_indent=f"{label:<11} ", subsequent_indent=" " * 12
                )
            )


@model_app.command("export", short_help="A checkpoint without its optimizer state.")
def model_export(
    checkpoint: Annotated[str, typer.Argument(help="a training checkpoint (.safetensors)")],
    out: Annotated[Path, typer.Option("--out", help="where to write the weights")],
) -> None:
    """The weights and metadata of a training checkpoint without its optimizer state: what
    ships (a third of the size), written atomically with its .json beside it."""
    from core.checkpoint import load_model, save_checkpoint
    from core.fileio import check_writable

    src = _checkpoint_arg(checkpoint)
    if src is None:
        raise SpnVizError("model export: name a training checkpoint, not the shipped one")
    if out.suffix != ".safetensors":
        raise SpnVizError(f"--out {out}: must end in .safetensors")
    dest = check_writable(out)
    model, meta = load_model(src)
    meta = {k: v for k, v in meta.items() if k not in ("config", "optimizer")}
    save_checkpoint(dest, model, meta)
    print(f"wrote {dest} ({dest.stat().st_size / 2**20:.1f} MB)")


@model_app.command("blend", short_help="Two checkpoints' weights interpolated.")
def model_blend(
    a: Annotated[str, typer.Argument(help="a checkpoint (`pretrained`: the shipped one)")],
    b: Annotated[str, typer.Argument(help="a checkpoint of the same config and features")],
    out: Annotated[Path, typer.Option("--out", help="where to write the blend")],
    weight: Annotated[
        float, typer.Option("--weight", help="B's share: (1 - W) * A + W * B, in [0, 1]")
    ] = 0.5,
) -> None:
    """(1 - W) * A + W * B, tensor by tensor: two fine-tunes of one model interpolated in
    weight space (WiSE-FT), e.g. a DAgger round and the checkpoint it started from. Written
    atomically with its .json beside it; the metadata names both."""
    from core.checkpoint import PRETRAINED, blend_models, save_checkpoint
    from core.fileio import check_writable
    from core.plugins import PRETRAINED_NAMES

    if out.suffix != ".safetensors":
        raise SpnVizError(f"--out {out}: must end in .safetensors")
    paths = [str(PRETRAINED) if c in PRETRAINED_NAMES else c for c in (a, b)]
    dest = check_writable(out)
    model, meta = blend_models(*paths, weight)
    save_checkpoint(dest, model, meta)
    print(f"wrote {dest} ({dest.stat().st_size / 2**20:.1f} MB)")


def _scene_uris(spec: str) -> list[str]:
    """`synth:A..B` -> one URI per seed (`synth:A..B?family=F`: of family F, as training's
    `--family-scenes F:A..B`); anything else (comma separated) as given."""
    from core.limits import MAX_EVAL_SCENES

    if spec.startswith("synth:") and ".." in spec:
        spec_range, q, query = spec.partition("?")
        lo, hi = parse_synth_range(spec_range, MAX_EVAL_SCENES)
        if hi - lo > MAX_EVAL_SCENES:
            raise SpnVizError(f"--scenes {spec}: {hi - lo} scenes, more than {MAX_EVAL_SCENES}")
        return [f"synth:{i}{q}{query}" for i in range(lo, hi)]
    uris = [u.strip() for u in spec.split(",") if u.strip()]
    if not uris:
        raise SpnVizError(f"--scenes {spec!r}: names no scene")
    return uris


def _checkpoint_labels(given: list[str]) -> list[str]:
    """Short names for planners compared in one table: checkpoints' file stems (or
    `pretrained`), other planners' names, numbered where two would read the same."""
    from core.plugins import planner_label

    stems = [planner_label(c) for c in given]
    return [s if stems.count(s) == 1 else f"{s}{k}" for k, s in enumerate(stems)]


def _checkpoint_arg(checkpoint: str | None) -> str | None:
    """A planner source (`core.plugins`), checked once here with its one-line error; None
    for the shipped checkpoint."""
    from core.plugins import PRETRAINED_NAMES, is_checkpoint, load_planner

    if checkpoint is None or checkpoint in PRETRAINED_NAMES:
        return None
    if is_checkpoint(checkpoint):
        from core.checkpoint import load_model

        load_model(checkpoint)  # a bad checkpoint fails here, once, with its one-line error
    else:
        load_planner(checkpoint)  # a planner that cannot be loaded, likewise
    return checkpoint


def _num_plans(checkpoint: str | None) -> int:
    """The number of plans of a planner source (None: the shipped checkpoint)."""
    from core.plugins import is_checkpoint, load_planner

    if not is_checkpoint(checkpoint):
        return int(load_planner(checkpoint).num_plans)
    from core.checkpoint import PRETRAINED, read_config

    return read_config(PRETRAINED if checkpoint is None else checkpoint).num_plans


DEFAULT_GATE = "estimated_contacts>1.1"


@app.command("eval", short_help="Closed-loop evaluation: Table 1's rates, events, a report.")
def eval_cmd(
    scenes: Annotated[
        str, typer.Option("--scenes", help="synth:A..B (B excluded), or comma-separated URIs")
    ],
    policies: Annotated[
        str,
        typer.Option(
            "--policies",
            help="comma-separated: mincost, mincostcc[:ALPHA[:MARGIN]], mincostcc-agents[:ALPHA[:MARGIN]], mincostcc-lights[:ALPHA[:MARGIN]], fixed:K, log",
        ),
    ] = "mincost,mincostcc,log",
    mode: ModeOpt = "closed_loop",
    checkpoint: Annotated[
        list[str] | None,
        typer.Option(
            "--planner",
            "--checkpoint",
            metavar="PLANNER",
            help=PLANNER_HELP + "; repeat it to compare planners on the same scenes in one table",
        ),
    ] = None,
    jobs: Annotated[int, typer.Option("--jobs", help="parallel processes")] = 1,
    executor: ExecutorOpt = "processes",
    address: AddressOpt = None,
    json_out: Annotated[
        Path | None, typer.Option("--json", help="write the report as JSON here")
    ] = None,
    per_family: Annotated[
        bool, typer.Option("--per-family", help="also print the rates per scene family")
    ] = False,
    sweep: Annotated[
        str | None,
        typer.Option(
            "--sweep",
            help="also MinCostCC at each ALPHA of this list (0,0.01,0.05,...): the report "
            "draws every rate against α and names the best α at progress >= 0.9",
        ),
    ] = None,
    sweep_margin: Annotated[
        str | None,
        typer.Option(
            "--sweep-margin", help="the check margin (m) of the --sweep policies (default 0.1)"
        ),
    ] = None,
    with_open_loop: Annotated[
        bool,
        typer.Option(
            "--open-loop",
            help="also evaluate the predictions at the log's own states every 0.5 s: errors, "
            "calibration of the plan and agent-mode probabilities, expert use, plan spread",
        ),
    ] = False,
    report_out: Annotated[
        Path | None,
        typer.Option("--report", help="write a self-contained HTML report here"),
    ] = None,
    baseline: Annotated[
        Path | None,
        typer.Option("--baseline", help="an earlier eval JSON to compare with (--fail-on)"),
    ] = None,
    fail_on: Annotated[
        str | None,
        typer.Option(
            "--fail-on",
            help="with --baseline: METRIC>RATIO,... fails (exit 3) when a policy's rate is "
            f"more than RATIO x the baseline's (default {DEFAULT_GATE})",
        ),
    ] = None,
    backend: BackendOpt = None,
) -> None:
    """Closed-loop evaluation: the paper's Table 1 and the Fig. 3a expert profile; the JSON
    keeps every scene's result and events."""
    use_backend(backend)
    from tqdm import tqdm

    from core.evaluation import EvalSpec, add_open_loop, against_baseline, closed_loop
    from core.policy import parse_policy
    from core.results import LOG
    from core.sim import MODES
    from spn_viz.tables import (
        format_diff_summary,
        format_expert_profile,
        format_families,
        format_gate,
        format_open_loop,
        format_table,
    )

    if mode not in MODES:
        raise SpnVizError(f"--mode {mode}: unknown mode (known: {', '.join(MODES)})")
    from core.limits import MAX_JOBS

    if not 1 <= jobs <= MAX_JOBS:
        raise SpnVizError(f"--jobs {jobs}: must be in 1..{MAX_JOBS}")
    names = [p.strip() for p in policies.split(",") if p.strip()]
    if sweep is not None:  # MinCostCC at each α, with the default check
        from core.policy import DEFAULT_MARGIN

        alphas = [a.strip() for a in sweep.split(",") if a.strip()]
        if len(alphas) < 2:
            raise SpnVizError(f"--sweep {sweep!r}: give two or more ALPHA values, comma separated")
        margin = f"{DEFAULT_MARGIN:g}" if sweep_margin is None else sweep_margin
        have = set()
        for n in names:  # a policy given twice by two names runs once
            try:
                have.add(parse_policy(n) if n != LOG else n)
            except ValueError:
                pass  # refused below with its line
        for a in alphas:
            n = f"mincostcc:{a}:{margin}"
            try:
                known = parse_policy(n) in have
            except ValueError as e:
                raise SpnVizError(f"--sweep: {e}") from None
            if not known:
                names.append(n)
    if not names:
        raise SpnVizError(f"--policies {policies!r}: names no policy")
    given = list(checkpoint or ["pretrained"])
    cks = [_checkpoint_arg(c) for c in given]
    labels = _checkpoint_labels(given)
    for ck in cks:
        n_plans = _num_plans(ck)
        for name in names:
            if name != LOG:
                try:
                    parse_policy(name, n_plans)
                except ValueError as e:
                    raise SpnVizError(f"--policies: {e}") from None
    from core.fileio import check_writable
    from core.sim import check_runnable
    from core.sources import load_scene

    for out in (json_out, report_out):
        if out is not None:
            check_writable(out)
    _check_executor(executor, address)
    uris = _scene_uris(scenes)
    spec = EvalSpec(
        tuple(uris), tuple(names), tuple(zip(labels, given, cks, strict=True)), mode, scenes,
        jobs, executor, address, with_open_loop,
    )  # fmt: skip
    base = None
    if fail_on is not None and baseline is None:
        raise SpnVizError("--fail-on: only with --baseline (the rates it compares with)")
    if baseline is not None:
        from core.analysis import parse_gate
        from core.results import Report

        fail_on = DEFAULT_GATE if fail_on is None else fail_on
        base = Report.read(baseline)
        parse_gate(fail_on)
        gated = sorted(set(spec.policy_names()) & set(base.policies))
        if not gated:
            raise SpnVizError(
                f"--baseline {baseline}: shares no policy with this evaluation (it has "
                f"{', '.join(base.policies) or 'none'}): the gate would pass on nothing"
            )
        for n in gated:
            if not base.policies[n].miles > 0:
                raise SpnVizError(f"--baseline {baseline}: its {n} drove no miles")
    for u in uris[:1]:
        check_runnable(load_scene(u))  # fail early on a bad scene
    with tqdm(total=spec.runs, desc="runs", unit="run") as bar:
        report = closed_loop(spec, progress=bar.update)
    if with_open_loop:
        with tqdm(total=len(uris) * len(cks), desc="open loop", unit="scene") as bar:
            report = add_open_loop(report, spec, progress=bar.update)
    fails = []
    if base is not None:
        report, fails = against_baseline(report, base, str(baseline), fail_on)
    print(format_table(report))
    for f in report.failed:
        print(f"failed: {f.policy} {f.uri}: {f.error}")
    for text, asked in (
        (format_families(report), per_family),
        (format_expert_profile(report), True),
        (format_open_loop(report), with_open_loop),
        (format_diff_summary(report), True),
        (format_gate(report), True),
    ):
        if asked and text:
            print()
            print(text)
    if json_out is not None:
        report.write(json_out)
        print(f"wrote {json_out}")
    if report_out is not None:
        from spn_viz.report import write_report

        print(f"wrote {write_report(report, report_out)}")
    if fails:
        for line in fails:
            typer.echo(line, err=True)
        raise typer.Exit(3)
    if report.failed:
        typer.echo(f"error: {len(report.failed)} of {spec.runs} runs failed", err=True)
        raise typer.Exit(4)


@app.command("report")
def report_cmd(
    eval_json: Annotated[Path, typer.Argument(help="an eval JSON (spn-viz eval --json)")],
    out: Annotated[Path, typer.Option("--out", help="the HTML file to write")] = Path(
        "report.html"
    ),
) -> None:
    """A self-contained HTML report of an evaluation (opens offline)."""
    from core.fileio import check_writable
    from core.results import Report
    from spn_viz.report import write_report

    check_writable(out)
    rep = Report.read(eval_json)
    print(f"wrote {write_report(rep, out, f'spn-viz evaluation: {eval_json.name}')}")


def _planner(policy: str, checkpoint: str | None, base=None):
    """A planner for `policy`; `base` (a Planner) shares its already loaded network."""
    from core.plugins import load_planner
    from core.policy import PolicyError, parse_policy

    try:
        parse_policy(policy)
        if base is not None:
            return base.with_policy(policy)
        return load_planner(checkpoint, policy)  # a bad source: its one-line error
    except PolicyError as e:
        raise SpnVizError(f"--policy: {e}") from None


def _simulate(scene, planner, mode: str, desc: str):
    from dataclasses import replace

    from tqdm import tqdm

    from core.metrics import evaluate_run
    from core.sim import MODES, simulate

    if mode not in MODES:
        raise SpnVizError(f"--mode {mode}: unknown mode (known: {', '.join(MODES)})")
    with tqdm(
        total=scene.num_frames - min(10, scene.num_frames - 2), desc=desc, unit="frame"
    ) as bar:
        run = simulate(scene, planner, mode, progress=bar.update if mode != "open_loop" else None)
        bar.update(bar.total - bar.n)
    return replace(run, events=evaluate_run(run).events)


@app.command("record", short_help="Simulate scenes and write rerun recordings.")
def record_cmd(
    scene: Annotated[str | None, typer.Option("--scene", help="scene URI")] = None,
    scenes: Annotated[
        str | None,
        typer.Option(
            "--scenes",
            help="many scenes (synth:A..B, B excluded, or comma-separated URIs) into --out-dir, with "
            "index.json and index.html",
        ),
    ] = None,
    out_dir: Annotated[
        Path, typer.Option("--out-dir", help="with --scenes: the folder to write")
    ] = Path("recordings"),
    jobs: Annotated[int, typer.Option("--jobs", help="with --scenes: parallel processes")] = 1,
    executor: Annotated[
        str,
        typer.Option(
            "--executor",
            help="with --scenes: processes (--jobs) or ray (pip install -e .[ray])",
        ),
    ] = "processes",
    address: AddressOpt = None,
    policy: PolicyOpt = "mincostcc",
    mode: ModeOpt = "closed_loop",
    experts: Annotated[
        str | None, typer.Option("--experts", help="'all': also every FixedExpert(k), closed loop")
    ] = None,
    checkpoint: CheckpointOpt = None,
    out: Annotated[
        Path | None, typer.Option("--out", help="the .rrd to write (default recordings/NAME.rrd)")
    ] = None,
    spawn: Annotated[
        bool, typer.Option("--spawn", help="open the native viewer on the file")
    ] = False,
    serve: Annotated[
        bool, typer.Option("--serve", help="serve rerun's web viewer on 127.0.0.1")
    ] = False,
    port: Annotated[int, typer.Option("--port", help="web viewer port with --serve")] = 9090,
    grpc_port: Annotated[
        int, typer.Option("--grpc-port", help="rerun's gRPC data port with --serve")
    ] = 9876,
    backend: BackendOpt = None,
    explain: Annotated[
        bool,
        typer.Option(
            "--explain",
            help="also log, per frame, each input agent's removal influence on the chosen "
            "plan (agents coloured by it) and what the input cut (about 0.1 s a frame)",
        ),
    ] = False,
) -> None:
    """Simulate a scene (or many) and write a rerun recording of each run."""
    use_backend(backend)
    from core.fileio import check_writable, output_file
    from core.sim import check_runnable
    from core.sources import load_scene
    from spn_viz.recording import entity_name, record

    if experts not in (None, "all"):
        raise SpnVizError(f"--experts {experts}: only 'all' is known")
    if (scene is None) == (scenes is None):
        raise SpnVizError("record: give --scene URI or --scenes LIST (one of the two)")
    _check_executor(executor, address)
    if scenes is not None:
        _record_many(
            scenes, out_dir, jobs, policy, mode, experts == "all", checkpoint, explain,
            executor, address,
        )  # fmt: skip
        return
    if executor != "processes":
        raise SpnVizError("--executor: only with --scenes")
    if serve:
        check_port(port, "--port")
        check_port(grpc_port, "--grpc-port")
        if port == grpc_port:
            raise SpnVizError(f"--port and --grpc-port are both {port}: give two ports")
    if out is not None:
        check_writable(out)
    sc = check_runnable(load_scene(scene))
    planner = _planner(policy, checkpoint)
    run = _simulate(sc, planner, mode, f"{policy} {mode}")
    extra = {}
    if experts == "all":
        sim_mode = "closed_loop" if mode == "open_loop" else mode
        for k in range(planner.num_plans):
            expert = _planner(f"fixed:{k}", checkpoint, base=planner)
            extra[f"fixed:{k}"] = _simulate(sc, expert, sim_mode, f"fixed:{k} {sim_mode}")
    if out is None:
        tail = "-experts" if extra else ""
        out = output_file("recordings", f"{sc.id}-{mode}-{entity_name(policy)}{tail}", ".rrd")
    explanation = None
    if explain:
        from tqdm import tqdm

        from core.explain import explain_run

        with tqdm(total=len(run.frames), desc="explain", unit="frame") as bar:
            explanation = explain_run(planner, run, progress=bar.update)
    from core.plugins import provenance

    path = record(
        run, out, extra, checkpoint=provenance(checkpoint, planner), explanation=explanation
    )
    print(
        f"wrote {path} ({path.stat().st_size / 1e6:.1f} MB, {len(run.frames)} frames, "
        f"{len(run.events)} events)"
    )
    if spawn or serve:
        from spn_viz.recording import open_viewer

        open_viewer(path, serve=serve, port=port, grpc_port=grpc_port)


def _record_many(
    scenes: str,
    out_dir: Path,
    jobs: int,
    policy: str,
    mode: str,
    experts: bool,
    checkpoint,
    explain: bool = False,
    executor: str = "processes",
    address: str | None = None,
) -> None:
    from tqdm import tqdm

    from core.fileio import output_dir
    from core.limits import MAX_JOBS
    from core.sim import MODES
    from spn_viz.batch import RecordJob, record_many, write_index

    if not 1 <= jobs <= MAX_JOBS:
        raise SpnVizError(f"--jobs {jobs}: must be in 1..{MAX_JOBS}")
    if mode not in MODES:
        raise SpnVizError(f"--mode {mode}: unknown mode (known: {', '.join(MODES)})")
    ck = _checkpoint_arg(checkpoint)
    from core.policy import parse_policy

    try:
        parse_policy(policy, _num_plans(ck))
    except ValueError as e:
        raise SpnVizError(f"--policy: {e}") from None
    uris = _scene_uris(scenes)
    folder = output_dir(out_dir)
    todo = [RecordJob(u, policy, mode, experts, str(folder), explain) for u in uris]
    with tqdm(total=len(todo), desc="recordings", unit="scene") as bar:

        def tick(entry: dict) -> None:
            bar.update(1)
            if entry.get("error"):
                tqdm.write(f"failed: {entry['error']}")

        entries = record_many(todo, ck, jobs, tick, executor, address)
    js, page = write_index(entries, folder)
    failed = [e for e in entries if e.get("error")]
    print(f"wrote {len(entries) - len(failed)} recordings, {js} and {page}")
    if failed:
        typer.echo(f"error: {len(failed)} of {len(entries)} scenes failed (see {js})", err=True)
        raise typer.Exit(4)


@app.command("import")
def import_cmd(
    src: Annotated[
        str,
        typer.Argument(
            help="av2:DIR, l5kit:PATH.zarr[#SCENE], scenarionet:FILE.pkl, or a bare path to one"
        ),
    ],
    out: Annotated[Path, typer.Option("--out", help="FILE.mcap to write")],
) -> None:
    """Import a real scene into an MCAP scene log."""
    from core.fileio import check_writable
    from core.scene_log import write_scene
    from core.sources import load_scene

    check_writable(out)
    scene = load_scene(src)
    path = write_scene(scene, out)
    print(f"wrote {path}: {scene.id}, {scene.num_frames} frames, {scene.agents.num_objects} agents")


@app.command("export-run", short_help="Simulate a scene and write the run for Foxglove.")
def export_run_cmd(
    scene: Annotated[str, typer.Option("--scene", help="scene URI")],
    out: Annotated[
        Path, typer.Option("--out", help="run.mcap to write (Foxglove SceneUpdate messages)")
    ],
    policy: PolicyOpt = "mincostcc",
    mode: ModeOpt = "closed_loop",
    checkpoint: CheckpointOpt = None,
    backend: BackendOpt = None,
) -> None:
    """Simulate a scene and write the run for Foxglove (plans, predictions, collisions)."""
    use_backend(backend)
    from core.fileio import check_writable
    from core.sim import check_runnable
    from core.sources import load_scene
    from spn_viz.foxglove_export import export_run

    check_writable(out)
    sc = check_runnable(load_scene(scene))
    run = _simulate(sc, _planner(policy, checkpoint), mode, f"{policy} {mode}")
    path = export_run(run, out)
    print(f"wrote {path} ({path.stat().st_size / 1e6:.1f} MB, {len(run.frames)} frames)")


@app.command("video", short_help="Simulate a scene and write it as an MP4 or GIF video.")
def video_cmd(
    scene: Annotated[str, typer.Option("--scene", help="scene URI")],
    out: Annotated[Path, typer.Option("--out", help="run.mp4 (H.264) or run.gif to write")],
    policy: PolicyOpt = "mincostcc",
    mode: ModeOpt = "closed_loop",
    checkpoint: CheckpointOpt = None,
    size: Annotated[
        str, typer.Option("--size", help="WIDTHxHEIGHT in pixels, even numbers")
    ] = "960x720",
    speed: Annotated[
        float, typer.Option("--speed", help="playback speed: 1 real time, 2 twice as fast")
    ] = 1.0,
    predictions: Annotated[
        bool,
        typer.Option("--predictions/--no-predictions", help="draw the agents' predictions"),
    ] = True,
    backend: BackendOpt = None,
) -> None:
    """Simulate a scene and write the top-down view with the debugger's look (plans by
    probability, the chosen plan, predictions, lights, collisions, a caption of frame,
    time and choice) as an MP4 or GIF, for a pull request or a bug report."""
    use_backend(backend)
    from tqdm import tqdm

    from core.fileio import check_writable
    from core.sim import check_runnable
    from core.sources import load_scene
    from spn_viz.video import FORMATS, VideoOptions, write_video

    if out.suffix.lower() not in FORMATS:
        raise SpnVizError(f"--out {out}: the file must end in .mp4 or .gif")
    try:
        width, height = (int(x) for x in size.lower().split("x"))
    except ValueError:
        raise SpnVizError(f"--size {size!r}: give WIDTHxHEIGHT, e.g. 960x720") from None
    options = VideoOptions(width, height, speed=speed, predictions=predictions)
    if width % 2 or height % 2 or not 64 <= min(width, height) <= max(width, height) <= 3840:
        raise SpnVizError(f"--size {size}: need even sizes from 64 to 3840 px")
    if not 0.1 <= speed <= 10:
        raise SpnVizError(f"--speed {speed}: must be in 0.1..10")
    check_writable(out)
    sc = check_runnable(load_scene(scene))
    if mode not in ("closed_loop", "closed_loop_reactive", "open_loop"):
        raise SpnVizError(f"--mode {mode}: unknown mode")
    run = _simulate(sc, _planner(policy, checkpoint), mode, f"{policy} {mode}")
    with tqdm(total=len(run.frames), desc="video", unit="frame") as bar:
        path = write_video(run, out, options, progress=bar.update)
    print(
        f"wrote {path} ({path.stat().st_size / 1e6:.1f} MB, {len(run.frames)} frames, "
        f"{len(run.frames) * sc.dt / speed:.1f} s)"
    )


@app.command("serve")
def serve_cmd(
    scene: Annotated[
        list[str] | None, typer.Option("--scene", help="a scene URI (repeatable)")
    ] = None,
    scenes_dir: Annotated[
        Path | None, typer.Option("--scenes-dir", help="a folder of .mcap scene logs")
    ] = None,
    checkpoint: CheckpointOpt = None,
    host: Annotated[
        str, typer.Option("--host", help="address to bind (default loopback only)")
    ] = "127.0.0.1",
    port: Annotated[int, typer.Option("--port", help="port (the next free one if taken)")] = 8080,
    out_dir: Annotated[
        Path, typer.Option("--out-dir", help="where the Export tab writes on the server")
    ] = Path("recordings"),
    frame: Annotated[
        int | None, typer.Option("--frame", help="open the first scene at this scene frame")
    ] = None,
    policy: Annotated[
        str | None, typer.Option("--policy", help="open with this policy (default mincostcc)")
    ] = None,
    eval_json: Annotated[
        Path | None,
        typer.Option("--eval", help="an eval JSON: a Triage tab walks through its events"),
    ] = None,
    ghost_checkpoint: Annotated[
        list[str] | None,
        typer.Option(
            "--ghost-planner",
            "--ghost-checkpoint",
            metavar="PLANNER",
            help="another planner (as --planner) the Compare ghost can drive (repeatable)",
        ),
    ] = None,
    backend: BackendOpt = None,
) -> None:
    """Serve the web debugger."""
    use_backend(backend)
    from core.sources import load_scene
    from spn_viz.debugger import Start, scenes_from, serve, triage_events

    triage = None
    if eval_json is not None:
        from core.results import Report

        triage = triage_events(Report.read(eval_json))
        from core.policy import PolicyError, parse_policy

        n_plans = _num_plans(None if checkpoint in (None, "pretrained") else checkpoint)
        for p in sorted({e.policy for e in triage}):
            try:  # an event's policy must be one this server's model can run
                parse_policy(p, n_plans)
            except PolicyError as e:
                raise SpnVizError(f"--eval {eval_json}: an event's {e}") from None
        if not triage:
            raise SpnVizError(f"--eval {eval_json}: the evaluation has no events to triage")
        if not scene and scenes_dir is None:  # open on the worst event's scene
            scene = [triage[0].uri]

    check_port(port, "--port")
    check_host(host)
    if scenes_dir is not None and not scenes_dir.is_dir():
        raise SpnVizError(f"--scenes-dir {scenes_dir}: not a directory")
    scenes = scenes_from(list(scene or []), scenes_dir)
    # the scenes named on the command line must load first; a folder's load when chosen
    # (serving starts at once however many logs it holds; a bad one says so in the page)
    loaded = [load_scene(uri) for uri in (scene or [next(iter(scenes.values()))])]
    if frame is not None and not 0 <= frame < loaded[0].num_frames:
        raise SpnVizError(
            f"--frame {frame}: {loaded[0].id} has frames 0..{loaded[0].num_frames - 1}"
        )
    ck = _checkpoint_arg(checkpoint)
    ghosts = None
    if ghost_checkpoint:
        labels = _checkpoint_labels([checkpoint or "pretrained", *ghost_checkpoint])[1:]
        ghosts = {lb: _checkpoint_arg(c) for lb, c in zip(labels, ghost_checkpoint, strict=True)}
    if policy is not None:
        from core.policy import parse_policy

        try:
            parse_policy(policy, _num_plans(ck))
        except ValueError as e:
            raise SpnVizError(f"--policy: {e}") from None
    from core.fileio import output_dir

    output_dir(out_dir)
    serve(
        scenes, ck, host=host, port=port, out_dir=out_dir, start=Start(frame, policy),
        triage=triage, ghosts=ghosts,
    )  # fmt: skip


@app.command("demo", short_help="The main job: the web debugger on built-in scenes.")
def demo_cmd(
    port: Annotated[int, typer.Option("--port", help="port (the next free one if taken)")] = 8080,
    planner: Annotated[
        str | None,
        typer.Option("--planner", metavar="PLANNER", help=PLANNER_HELP + " (default pretrained)"),
    ] = None,
) -> None:
    """The main job: synthetic scenes of every family, the shipped checkpoint (or
    --planner), served on 127.0.0.1."""
    from spn_viz.debugger import default_scenes, serve

    check_port(port, "--port")
    serve(default_scenes(), _checkpoint_arg(planner), host="127.0.0.1", port=port)


def main(argv: list[str] | None = None) -> int:
    """Entry point: one-line `error: ...` on bad input (a traceback only with --debug)."""
    args = list(sys.argv[1:] if argv is None else argv)
    debug = "--debug" in args
    args = [a for a in args if a != "--debug"]
    try:
        code = app(args=args, prog_name="spn-viz", standalone_mode=False)
    except SystemExit as e:
        return e.code if isinstance(e.code, int) else (0 if e.code is None else 1)
    except NoArgsIsHelpError as e:
        print(e.format_message())  # a bare group: its help
        return 0
    except ClickException as e:  # usage errors: one line, like every other error
        ctx = getattr(e, "ctx", None)
        where = f"{ctx.command_path}: " if ctx is not None else ""
        msg = " ".join(e.format_message().split())
        print(f"error: {where}{msg} (see --help)", file=sys.stderr)
        return 1
    except SpnVizError as e:
        if debug:
            raise
        print(f"error: {' '.join(str(e).split())}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130
    except Exception as e:  # a bug of ours: still one line, the traceback behind --debug
        if debug:
            raise
        first = " ".join(str(e).split())[:300]
        print(
            f"error: unexpected {type(e).__name__}: {first} (run again with --debug for the "
            "traceback, and please report it)",
            file=sys.stderr,
        )
        return 1
    return code if isinstance(code, int) else 0


if __name__ == "__main__":
    sys.exit(main())
