"""Monte Carlo safety evaluation: a seeded encounter model, paired runs, a result store, risk ratios.

Modules, one job each (``docs/montecarlo.md`` has the whole picture):

* :mod:`.distributions` — the distributions, each value from one uniform by its inverse CDF; the model-file form.
* :mod:`.model` — :class:`~.model.EncounterModel`: the fields, their defaults, TOML overrides.
* :mod:`.sampler` — encounter ``i`` of seed ``s`` from its own counter-based streams.
* :mod:`.construct` — the participants placed at their unequipped CPA; the scenario and its file.
* :mod:`.rows` — one store row: the sampled parameters and every scalar metric of a run.
* :mod:`.worker` — what a worker does with a chunk (local process or Dask worker).
* :mod:`.store` — the SQLite store, unique per (seed, index, equipped).
* :mod:`.engine` — where chunks run: the local process pool (default) or a Dask cluster.
* :mod:`.batch` — the coordinator: lazy chunks, streaming to the store, retries, progress.
* :mod:`.stats` — Clopper-Pearson intervals and the risk ratio's interval.
* :mod:`.report` — the report: text, JSON, plots, the worst encounters as scenario files.

Nothing here imports Dask except :class:`~.engine.DaskEngine`, when it is made.
"""
