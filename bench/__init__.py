"""The benches (run as scripts, `PYTHONPATH=. python bench/<name>.py`) and what they share:
bench.results (the saved-result format) and bench.tables (the docs' figure tables from them)."""
