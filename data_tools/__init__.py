"""Dataset production: simulate, import, annotate, QA, split, export (``usseg-data``)."""
