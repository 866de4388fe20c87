"""The application: what only commands need.

* ``cli.py``: the ``quadcrawler`` command (the argument parser, one function per subcommand);
* ``bench.py``: ``quadcrawler bench``, the speed figures;
* ``output.py``: a command's output folders and files, written atomically (to a
  temporary place, renamed; leftovers of killed runs cleaned), the ``--rerun``
  path check, JSON writing (on the core's file primitives, ``_files.py``);
* the report writers: ``simulate_report.py`` (``quadcrawler simulate``'s run
  folder, also timed by ``bench``), ``reproduce.py`` (the paper's verification:
  figures, ``metrics.json``, ``report.html``), ``control_report.py``
  (``quadcrawler control``), ``stability_report.py`` (``quadcrawler stability``),
  ``hydraulics_sheet.py`` (``quadcrawler hydraulics``), ``bus_report.py``
  (``sil``, ``replay``, ``dbc``).

No domain module imports this package (``docs/architecture.md``).
"""
