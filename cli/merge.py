"""`mcnd merge RUN`: the global mesh of a run's registered agents, offline."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer


def merge(
    run: Annotated[Path, typer.Argument(metavar="RUN", help="Run folder (RUN/agent<k>/).")],
    out: Annotated[
        Path | None,
        typer.Option("--out", metavar="F.ply", help="Mesh to write (default RUN/global_mesh.ply)."),
    ] = None,
    voxel: Annotated[float, typer.Option("--voxel", help="Marching-cubes voxel (m).")] = 0.02,
    anchor: Annotated[
        int | None,
        typer.Option("--anchor", help="Merge this agent's component (default: the lowest id)."),
    ] = None,
    threads: Annotated[
        int | None,
        typer.Option(
            "--threads", help="torch CPU threads (default: the run's mapping.threads; 0 = all)."
        ),
    ] = None,
) -> None:
    """Blend the fields of the agents that share a global frame into one mesh (frames.json)."""
    from mcnd.agent.pipeline import setup_torch
    from mcnd.collab.merge import global_mesh, load_agent_maps
    from mcnd.config import load_config
    from mcnd.errors import InputError

    if voxel <= 0:
        raise InputError("--voxel", "must be > 0")
    maps = load_agent_maps(run, anchor)
    d = run / f"agent{maps[0].agent}" if (run / f"agent{maps[0].agent}").is_dir() else run
    cfg = load_config(path=d / "config.toml")
    # torch's default (every core) spins its threads against each other on a shared
    # machine: on 2 busy cores the 300-frame merge took 139 s CPU with 2 threads, 14 with 1
    setup_torch(cfg.mapping.threads if threads is None else threads, where="--threads")
    trunc = cfg.mapping.truncation_m
    mesh = global_mesh(maps, voxel, trunc, keep_near_m=cfg.fusion.global_mesh_keep_m)
    path = out or run / "global_mesh.ply"
    mesh.write_ply(path)
    agents = ", ".join(str(m.agent) for m in maps)
    print(
        f"{path}: agents {agents} in agent {maps[0].agent}'s frame, {len(mesh.vertices)} vertices"
    )


def register(app: typer.Typer) -> None:
    app.command()(merge)
