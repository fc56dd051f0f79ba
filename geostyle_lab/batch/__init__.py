"""Batch and sweep runs on Ray: many (mesh, style, settings) jobs, one results table.

A *manifest* (YAML) lists jobs and/or grids of jobs sharing a ``base`` config::

    base:
      preset: demo                 # paper | official | demo
      overrides: {iters: 120}      # or ["iters=120", ...]
      style: refs/table_tall       # default style folder of every job (or lora: FILE)
    jobs:
      - {mesh: sample:table, name: table-default}
      - {mesh: meshes/bunny.obj, style: refs/bunny, overrides: {lambda_sym: 5}}
    grid:                          # a mapping, or a list of them
      mesh: [sample:table, sample:quadruped, sample:humanoid]
      overrides:
        lambda_sym: [0, 1, 10]
        symmetry: [on, off]

Relative paths are relative to the manifest's folder. A grid is the product of its ``mesh``,
``style``/``lora`` and override lists, in that order. Every job gets a stable id: a readable slug
(its name, or mesh, style and overrides) and a short hash of its content (mesh, style, LoRA, base
preset and effective overrides as written in the manifest, after type coercion), so the same
manifest always gives the same ids, reordering keeps them and equal jobs collide (an error).

:func:`run_batch` runs the jobs as Ray tasks with declared resources (a local Ray instance, or a
cluster by address), one output folder per job (``OUT/jobs/<id>/``, the normal output of
:func:`geostyle_lab.run.stylize.stylize_job` plus ``job.json``), skips finished jobs, resumes interrupted
ones from their checkpoints, records a failing job's one-line error without stopping the others,
and writes ``OUT/summary.csv``, ``summary.md`` and ``summary.html`` (thumbnails, sortable
columns). Ray is imported only when jobs run. See docs/batch.md.

Modules: :mod:`~geostyle_lab.batch.manifest` (the manifest's schema and its expansion into jobs),
:mod:`~geostyle_lab.batch.jobs` (one job in its folder), :mod:`~geostyle_lab.batch.ray_runner`
(the jobs as Ray tasks), :mod:`~geostyle_lab.batch.report` (the summary table).
"""

from geostyle_lab.batch.jobs import job_is_done, one_line_error, run_job
from geostyle_lab.batch.manifest import Job, Manifest, expand_manifest, load_manifest
from geostyle_lab.batch.ray_runner import (
    RAY_REQUIREMENT,
    BatchResult,
    import_ray,
    prepare_batch_dir,
    run_batch,
)
from geostyle_lab.batch.report import (
    METRIC_COLUMNS,
    SUMMARY_COLUMNS,
    check_sort,
    dry_run_table,
    sort_rows,
    write_summary,
)

__all__ = [
    "BatchResult",
    "Job",
    "METRIC_COLUMNS",
    "Manifest",
    "RAY_REQUIREMENT",
    "SUMMARY_COLUMNS",
    "check_sort",
    "dry_run_table",
    "expand_manifest",
    "import_ray",
    "job_is_done",
    "load_manifest",
    "one_line_error",
    "prepare_batch_dir",
    "run_batch",
    "run_job",
    "sort_rows",
    "write_summary",
]
