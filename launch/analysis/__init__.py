"""signalfree.launch.analysis: what is computed from a run after the fact, never by a node.

- ``assessment.py`` — the one verdict, findings, travel times and trip costs of a run
- ``safety.py`` — the safety rules on applied trajectories (used by the assessment)
- ``summary.py`` — the run's summary (``signalfree run``), built on the assessment
- ``cost.py``, ``prices.py`` — trip costs and the UK price series (``data/prices.csv``)
- ``run_metadata.py`` — the scenario and params records of a log
"""
