"""
Applications on top of the library: the command line, bags, batches, the demo.

* cli.py: ``lie-registration`` (align, bag, batch, reconstruct, demo);
  signals.py: its Ctrl-C and SIGTERM handling (never lost, never silent).
* bag.py: ``lie-registration bag``, a bag through the node's rules offline.
* batch.py: ``lie-registration batch``, many pairs or bags, resumable;
  manifest.py reads its manifest, batch_tasks.py is one item's work in a
  worker, executors.py the local processes (ray_executor.py: Ray),
  tables.py the table.
* reconstruct.py: ``lie-registration reconstruct``, two images' matches to
  a cloud with covariances (vision/).
* demo.py: ``make demo``.  datasets.py: the GPS Istanbul data of N&K
  Table 1 and where ../shared/data is.
"""
