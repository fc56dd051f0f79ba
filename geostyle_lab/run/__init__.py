"""One stylization run.

- :mod:`.stylizer` — :class:`~.stylizer.Stylizer`, the state of a run and its ``step``;
- :mod:`.stylize` — the driver: :func:`~.stylize.stylize` and :func:`~.stylize.stylize_job`
  (``geostyle stylize`` and a batch job);
- :mod:`.checkpoints` — checkpoint files and the run identity a resumed checkpoint must match;
- :mod:`.outputs` — the output folder: its files, atomic writes, lock, staging;
- :mod:`.interrupt` — Ctrl-C and SIGTERM deferred to the end of an iteration.
"""
