"""Results to figures, comparison tables and a report.

- :mod:`~iasa.reporting.results`: load and check a sweep's results folder.
- :mod:`~iasa.reporting.comparisons`: pure tables over the per-copilot table
  (settings with CIs, the paper's two comparisons, the cross-evaluation).
- :mod:`~iasa.reporting.figures`: Figures 2 and 3, the adaptive method, training curves.
- :mod:`~iasa.reporting.report`: the HTML report and the Markdown summary.
- :mod:`~iasa.reporting.commands`: ``iasa report`` and ``iasa figures``.
"""
