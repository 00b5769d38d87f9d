"""The generated parts of the docs: marked blocks, the parameter reference (docs/FILTERS.md), the quality
tables (docs/QUALITY.md) and the filmstrips. ``make docs`` runs them; tests check the docs do not drift."""
