"""Tiled ``scaffold generate`` (``--max-memory``, ``--devices``, ``--scheduler``): bricks streamed
to a binary STL, seams checked on the way."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np


def _devices(spec: str | None) -> list[str] | None:
    from scaffold.device import cuda_devices

    if not spec:
        return None
    if spec == "all":
        found = cuda_devices()
        if not found:
            raise ValueError("--devices all: Warp sees no CUDA device")
        return found
    return [d.strip() for d in spec.split(",") if d.strip()]


def _client(address: str | None):
    if not address:
        return None, None
    try:
        from dask.distributed import Client, LocalCluster
    except ImportError:
        raise ValueError("--scheduler needs Dask: pip install 'warp-scaffold[dask]'") from None
    if address.startswith("local"):
        n = int(address.split(":")[1]) if ":" in address else 2
        cluster = LocalCluster(
            n_workers=n, threads_per_worker=1, processes=True, dashboard_address=None
        )
        return Client(cluster), cluster
    if not address.startswith(("tcp://", "tls://", "inproc://")):
        raise ValueError(f"--scheduler {address!r}: expected tcp://HOST:PORT or local[:N]")
    return Client(address), None


def run_tiled(args, lattice, domain, grid, region_size=None, outputs=None) -> dict:
    """Generate brick by brick into ``args.output`` (as part of ``outputs``, an
    :class:`~scaffold.io.files.OutputSet`, when given); returns the report."""
    from tqdm import tqdm

    from scaffold.generate import _versions, design_report, region_report
    from scaffold.io.mesh import stl_stream
    from scaffold.tiled import brick_seams, iter_tiled

    if Path(args.output).suffix.lower() != ".stl" or args.ascii:
        raise ValueError("tiled generation streams binary STL: use -o FILE.stl without --ascii")
    from scaffold.device import available_memory_bytes

    if args.max_memory is not None and not args.max_memory > 0:
        raise ValueError(f"--max-memory must be positive, got {args.max_memory:g} GB")
    max_memory = args.max_memory * 1e9 if args.max_memory else 0.5 * available_memory_bytes()
    client, cluster = _client(args.scheduler)
    bar = tqdm(
        desc="bricks",
        unit="brick",
        file=sys.stderr,
        disable=args.quiet or not sys.stderr.isatty(),
        leave=False,
    )

    def progress(done, total):
        bar.total = total
        bar.update(done - bar.n)

    area = volume = 0.0
    triangles, euler, bad, prev_top = 0, 0, 0, None
    seams_ok = True
    summary = {}
    try:
        with stl_stream(args.output, outputs=outputs) as add:
            for item in iter_tiled(
                lattice,
                domain,
                grid,
                device=args.device,
                devices=_devices(args.devices),
                max_memory=max_memory,
                keep_islands=args.keep_islands,
                mesher=args.mesher,
                region_size=region_size,
                client=client,
                progress=progress,
            ):
                if isinstance(item, dict):
                    summary = item
                    continue
                mesh, b = item.mesh, item.brick
                z = lambda row: np.float32(row * grid.voxel + grid.origin[2])  # noqa: E731
                seams = brick_seams(mesh, z(b.z0), z(b.z1))
                if prev_top is not None and not np.array_equal(prev_top, seams.bottom):
                    seams_ok = False
                prev_top = seams.top
                bad += seams.stray + seams.overused
                euler += seams.euler
                area += mesh.area_mm2
                volume += mesh.volume_mm3
                triangles += len(mesh.faces)
                add(mesh)
            watertight = (
                seams_ok and bad == 0 and len(prev_top if prev_top is not None else []) == 0
            )
            if not watertight:
                raise ValueError("the tiled mesh does not close at its seams; nothing was written")
    finally:
        bar.close()
        if client is not None:
            client.close()
        if cluster is not None:
            cluster.close()
    return {
        **design_report(lattice, domain, grid),
        "tiled": {
            k: summary[k] for k in ("bricks", "brick_rows", "devices", "proxy_grid_nodes_zyx")
        },
        "porosity_target": summary["porosity_target"],
        "porosity_voxel": summary["porosity_voxel"],
        "porosity_mesh": 1.0 - volume / domain.volume_mm3,
        **region_report(summary["regions"]),
        "level": summary["level"],
        "watertight": watertight,
        "triangles": triangles,
        "surface_area_mm2": area,
        "solid_volume_mm3": volume,
        "domain_volume_mm3": domain.volume_mm3,
        "euler_number": euler,
        "bodies": 1 if summary["islands"]["removed"] else None,
        "islands": {**summary["islands"], "volume_mm3": None, "cavity_volume_mm3": None},
        "device": ",".join(summary["devices"]),
        "timings_s": summary["timings_s"],
        "versions": _versions(),
    }
