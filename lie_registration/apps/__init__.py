"""
Applications on top of the library: the command line, bags, the demo.

* cli.py: ``lie-registration`` (align, bag, demo); signals.py: its Ctrl-C
  and SIGTERM handling (never lost, never silent).
* bag.py: ``lie-registration bag``, a bag through the node's rules offline.
* reconstruct.py: ``lie-registration reconstruct``, two images' matches to
  a cloud with covariances (vision/).
* demo.py: ``make demo``.  datasets.py: the GPS Istanbul data of N&K
  Table 1 and where ../shared/data is.
"""
