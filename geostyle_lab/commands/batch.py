"""``geostyle batch``: run a manifest of (mesh, style, settings) jobs on Ray, one results table.

Jobs run as Ray tasks (a local Ray instance, or a cluster with --address), each into
OUT/jobs/<id>/; OUT/summary.csv, summary.md and summary.html gather the metrics and thumbnails.
Rerunning the same manifest skips finished jobs and resumes interrupted ones. Exit code 0 when
every job finished, 1 when some failed (their errors are in the table), 2 for a bad manifest.
See docs/batch.md.
"""

from __future__ import annotations

import warnings
from pathlib import Path

from geostyle_lab.batch import check_sort, dry_run_table, load_manifest, run_batch
from geostyle_lab.commands import COMMANDS
from geostyle_lab.geometry.samples import sample_name


def register(subparsers) -> None:
    p = subparsers.add_parser("batch", help=COMMANDS["batch"], description=__doc__)
    p.add_argument("manifest", help="YAML manifest (jobs, grid, base)")
    p.add_argument("--out", required=True, help="output folder (OUT/jobs/<id>/, OUT/summary.*)")
    p.add_argument(
        "--address",
        help="Ray cluster to use: auto (the running local cluster) or ray://HOST:10001; "
        "default: start a local Ray instance",
    )
    p.add_argument("--cpus-per-job", type=float, default=1, help="CPUs each job reserves (default 1)")
    p.add_argument(
        "--gpus-per-job", type=float, default=0, help="GPUs each job reserves (default 0; >0 runs on cuda)"
    )
    p.add_argument("--local-cpus", type=int, help="CPUs of the local Ray instance (default: all)")
    p.add_argument("--sort", help="order of summary.csv/md by a column, e.g. chamfer_to_source or -seconds")
    p.add_argument("--dry-run", action="store_true", help="print the expanded jobs and exit (no Ray)")
    p.add_argument("--overwrite", action="store_true", help="rerun every job from scratch")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=run)


def run(args) -> int:
    manifest = load_manifest(args.manifest)
    if args.sort:
        check_sort(args.sort)
    if args.dry_run:
        print(dry_run_table(manifest))
        missing = [(job, job.mesh_path) for job in manifest.jobs
                   if job.mesh_path != job.mesh or sample_name(job.mesh) is None]
        missing = [(job, path) for job, path in missing if not Path(path).is_file()]
        for job, path in missing:  # the run would record these jobs as failed
            warnings.warn(f"{args.manifest}: job {job.id}: mesh {path} does not exist", stacklevel=2)
        return 0
    result = run_batch(
        manifest,
        args.out,
        address=args.address,
        cpus_per_job=args.cpus_per_job,
        gpus_per_job=args.gpus_per_job,
        local_cpus=args.local_cpus,
        overwrite=args.overwrite,
        sort=args.sort,
        progress=not args.no_progress,
    )
    n = len(result.rows)
    print(
        f"batch: {n} jobs, {len(result.ran)} ran, {len(result.skipped)} already done, "
        f"{len(result.failed)} failed, {result.seconds:.0f} s; summary in {result.out_dir}/summary.html"
    )
    for row in result.rows:
        if row["status"] != "done":
            print(f"  {row['id']}: {row['status']}: {row['error']}")
    return 0 if result.ok else 1
