"""Benchmarks and figures: ``python -m mi_heightfield.bench NAME`` writes into ``figures/``."""

from pathlib import Path

REPOSITORY = Path(__file__).resolve().parents[2]
FIGURES = REPOSITORY / 'figures'
SCENES = REPOSITORY / 'scenes'


def markdown_table(header, rows):
    """A GitHub-flavoured Markdown table of ``rows`` (sequences) under ``header``."""
    lines = ['| ' + ' | '.join(header) + ' |', '|' + '---|' * len(header)]
    lines += ['| ' + ' | '.join(str(cell) for cell in row) + ' |' for row in rows]
    return '\n'.join(lines) + '\n'
