"""`mcnd synth`: generate a synthetic multi-agent RGB-D scene with ground truth."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer


def synth(
    out: Annotated[Path, typer.Argument(help="Output folder (agent1..N/, mesh.ply, cam.json).")],
    agents: Annotated[int, typer.Option("--agents", help="Number of agents.")] = 2,
    frames: Annotated[int, typer.Option("--frames", help="Frames per agent.")] = 100,
    scene: Annotated[
        str, typer.Option("--scene", help="room, apartment (2-3 rooms) or corridor.")
    ] = "room",
    size: Annotated[str, typer.Option("--size", metavar="WxH", help="Image size.")] = "320x240",
    noise: Annotated[
        str,
        typer.Option(
            "--noise",
            help="none, kinect (depth noise, holes; RGB noise) or strong (3x the depth "
            "noise, blob holes, more RGB noise).",
        ),
    ] = "none",
    overlap: Annotated[
        float,
        typer.Option("--overlap", help="Fraction of viewed area shared by neighbouring agents."),
    ] = 0.3,
    seed: Annotated[int, typer.Option("--seed", help="Random seed (same seed, same files).")] = 0,
    path: Annotated[
        str,
        typer.Option(
            "--path",
            help="out-and-back (each agent sweeps its section and returns), or loop (once "
            "around the room/corridor tour, drift builds up until the start is seen again; "
            "--overlap does not apply).",
        ),
    ] = "out-and-back",
    texture: Annotated[
        float, typer.Option("--texture", help="Texture contrast: 1 rich .. 0.1 weak, 0 blank.")
    ] = 1.0,
    blank: Annotated[
        str | None,
        typer.Option("--blank", metavar="A:B", help="Frames A..B-1 lose their texture."),
    ] = None,
    zero_depth: Annotated[
        str | None,
        typer.Option("--zero-depth", metavar="A:B", help="Frames A..B-1 have no depth."),
    ] = None,
    cut: Annotated[
        str | None,
        typer.Option("--cut", metavar="A:B", help="Frames A..B-1 are removed (a jump)."),
    ] = None,
    speed: Annotated[
        float,
        typer.Option(
            "--speed",
            metavar="CM",
            help="Mean camera travel a frame in cm (out-and-back; 0 = the slowest path within "
            "2 cm / 2 deg a frame). Faster paths are not bounded per frame.",
        ),
    ] = 0.0,
    room: Annotated[
        str,
        typer.Option(
            "--room", metavar="WxD[xH]", help="Room size in metres for --scene room (3..12 m)."
        ),
    ] = "",
    length: Annotated[
        float,
        typer.Option(
            "--length",
            metavar="M",
            help="Corridor length in metres for --scene corridor (5..60; default random 9-11 m)."
            " A long corridor's loop needs about 100 frames a metre.",
        ),
    ] = 0.0,
) -> None:
    """Render a procedural indoor scene for N agents in the Replica layout, with the GT mesh."""
    from mcnd.data.camera import parse_size
    from mcnd.data.synth import SynthSpec, generate

    w, h = parse_size(size, "--size")
    room_m = _parse_room(room)
    spec = SynthSpec(
        agents=agents,
        frames=frames,
        scene=scene,
        width=w,
        height=h,
        noise=noise,
        overlap=overlap,
        seed=seed,
        path=path,
        texture=texture,
        blank=_range(blank, "--blank"),
        zero_depth=_range(zero_depth, "--zero-depth"),
        cut=_range(cut, "--cut"),
        speed_cm=speed,
        room_m=room_m,
        corridor_m=length,
    ).validate()
    r = generate(out, spec)
    for d in r.agent_dirs:
        print(f"{d}: {r.frames} frames {w}x{h} (results/, traj.txt, cam.json)")
    print(f"{r.out_dir / 'mesh.ply'}: GT mesh, {r.triangles} triangles; {r.out_dir / 'cam.json'}")
    if r.overlaps and path == "out-and-back":
        ov = ", ".join(f"{o:.2f}" for o in r.overlaps)
        print(f"overlap of neighbouring agents (asked {overlap:.2f}): {ov}")
        if max(abs(o - overlap) for o in r.overlaps) > 0.1:
            print(
                "note: this scene cannot place the agents that far apart (or close); "
                "fewer frames, fewer agents or a larger --scene (apartment, corridor) help"
            )
    print(
        f"motion per frame: mean {r.mean_step_cm:.2f} cm / {r.mean_step_deg:.2f} deg, "
        f"max {r.max_step_cm:.2f} cm / {r.max_step_deg:.2f} deg; "
        f"depth 5-95%: {r.depth_range_m[0]:.2f}-{r.depth_range_m[1]:.2f} m; {r.seconds:.1f} s"
    )


def _range(text: str | None, name: str) -> tuple[int, int] | None:
    """'A:B' -> (A, B); a clear error otherwise."""
    from mcnd.errors import InputError

    if text is None:
        return None
    try:
        a, b = (int(x) for x in text.split(":"))
    except ValueError:
        raise InputError(name, f"expected A:B (frame numbers), got {text!r}") from None
    return a, b


def _parse_room(text: str) -> tuple[float, ...]:
    """'7.2x5.8' or '7.2x5.8x2.9' -> metres; '' -> () (random size)."""
    from mcnd.errors import InputError

    if not text:
        return ()
    try:
        vals = tuple(float(v) for v in text.lower().split("x"))
    except ValueError:
        raise InputError("--room", f"expected WxD or WxDxH metres, got {text!r}") from None
    return vals


def register(app: typer.Typer) -> None:
    app.command()(synth)
