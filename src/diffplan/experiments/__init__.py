"""The paper's tables on the project's real-data benchmark: cells, a resumable result store, the
runner that trains and evaluates them, and the markdown tables and plots they make.

    cells.py    a frozen ``Cell`` per table row and seed; the six tables in the paper's layout
    store.py    one JSON result per cell, keyed by the hash of its full spec
    runner.py   ``run_experiment``: shared artefacts once, cells in local worker processes (or on Ray)
    tables.py   markdown tables (mean ± std over seeds, the paper's numbers beside)
    plots.py    score vs runtime (LLM schedules), score vs screening radius
"""
