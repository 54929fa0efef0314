"""``signalfree study``: the paper's parameter studies (Tang et al. 2023, §4, Figs. 3–4).

Three subcommands, all over the same cached runs (``docs/study.md``):

- ``tradeoff`` (Fig. 3): for each single-type fleet (all CV, all sHEV, all BEV) sweep the time
  weight W1 (``weights.time_per_s``) over a per-fleet grid, the other weights at their
  defaults; 10 seeds of 20 CAVs at 700 veh/h per lane each (a seed gives the same traffic for
  every fleet). Mean cost per CAV against mean travel time, one panel per price period
  (Oct 2021, Oct 2022), the sHEV with its plain and its SOC-corrected cost.
- ``prices`` (Fig. 4): per fleet, the W1 that gives a 12 s mean travel time (interpolated on
  that fleet's trade-off, then run), priced in every period of the price series.
- ``report -o DIR``: both, the sensitivity to a_max and t_δ, and ``DIR/report.md`` with the
  paper's claims beside ours.

Every finished run is a JSON file in the cache directory (default ``.signalfree-cache/study``)
named by a hash of (fleet, seed, n, rate, the full Params dict, the software version), so an
interrupted study resumes and a re-run is instant. Runs go to a ``spawn`` pool of ``--jobs``
workers (default min(2, cores)), one BLAS thread each.

Use::

    signalfree study report -o study-report              # the full study (~20 min, 2 free cores)
    signalfree study tradeoff --quick -o /tmp/q --jobs 1 # the whole path in seconds
    signalfree study prices --prices my_prices.csv

Exit codes: 0 ok; 1 a run had a safety violation (the outputs are still written); 2 unusable
input (a bad price CSV, an unknown period, bad arguments); 3 anything else (a run that failed).

The modules, in the order the data flows:

- ``design``: the study's fleets, W1 grids, seeds and sizes, and ``Setup`` (one invocation);
- ``tasks``: ``RunTask``, one run, and its cache key;
- ``runs``: one in-process run to its record (``compute_run``; ``assess_run`` is the one place
  a run is assessed), and the worker pool;
- ``cache``: ``RunStore``, the runs read from or written to the cache directory;
- ``aggregate``: records to costs per period, (fleet, W1) points, curves, the W1 search;
- ``studies``: ``tradeoff`` and ``prices_study``, the runs each needs and its result;
- ``claims``: the paper's claims beside the measured values, on one measure (SOC-corrected);
- ``sensitivity``: the gap claims over a_max and t_δ (short W1 grid, three seeds);
- ``figures``: the two figures;
- ``report``: the stdout tables and ``report.md``;
- ``rederive``: the claims table of a written report re-derived from its ``study.json`` (the
  test that every number of it comes from the commit's code);
- ``cli``: the arguments and the command (``add_arguments`` and ``command``, re-exported here
  for ``launch/cli.py``).

Every module imports only light things at its top; the solver, the runs and matplotlib are
imported where they are used (``tests/test_cli.py`` checks it).
"""

from __future__ import annotations

from signalfree.launch.study.cli import add_arguments, command

__all__ = ["add_arguments", "command"]
