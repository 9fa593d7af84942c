"""The comparison layer: a learning library and the tooling built on it.

* :mod:`comparisons.learning`: scenarios, data, cost predictors, decision losses,
  training, metrics, statistics and the seed's experiments (pure computation: no files,
  no printing, no argument parsing);
* :mod:`comparisons.tooling`: configuration, the sweep runner and its results store,
  reports, benchmarks, instance files and the ``diffsub`` command line.

The tooling imports the library, never the reverse (an import-linter contract).
"""
