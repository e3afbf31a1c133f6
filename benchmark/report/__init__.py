"""The reporting wing of the benchmark: turn run summaries into the paper's tables and figures.

- summary.py: summary.json, its schema, writing and loading (the only input of a report)
- tables.py: Tables I-III from summaries; render.py: Markdown and LaTeX renderings of a table
- figures.py: matplotlib figures; paper.py: quotations of the paper's tables; stats.py: Wilson intervals
- build.py: `bench report`, writing tables, figures and a README that names every number's source

Nothing here imports benchmark.run: a report needs only the summaries (tests/test_layering.py).
"""
