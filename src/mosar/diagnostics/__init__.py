"""Diagnostics: the analyses behind the diagnostic scripts in ``benchmarks/``, importable and tested; each
module is named after the script that drives it (the script keeps the command line and the printed tables)."""
