"""Tiled ``scaffold generate`` (``--max-memory``, ``--devices``, ``--scheduler``): bricks streamed
to a binary STL, seams checked on the way."""

from __future__ import annotations

import sys
from pathlib import Path


def _devices(spec: str | None) -> list[str] | None:
    from scaffold.runtime.device import cuda_devices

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

    from scaffold.generation.tiled import MeshStitch, iter_tiled, tiled_report
    from scaffold.io.mesh import stl_stream

    if Path(args.output).suffix.lower() != ".stl" or args.ascii:
        raise ValueError("tiled generation streams binary STL: use -o FILE.stl without --ascii")
    from scaffold.runtime.device import available_memory_bytes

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

    stitch = MeshStitch(grid, domain.origin)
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
                correct_regions=args.correct,
                client=client,
                progress=progress,
            ):
                if isinstance(item, dict):
                    summary = item
                    continue
                add(stitch.add(item))
            if not stitch.watertight:
                raise ValueError("the tiled mesh does not close at its seams; nothing was written")
    finally:
        bar.close()
        if client is not None:
            client.close()
        if cluster is not None:
            cluster.close()
    return tiled_report(summary, stitch, lattice, domain, grid, mesher=args.mesher)
