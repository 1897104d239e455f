"""The commands of ``asmcheck``, one module per command group; :mod:`asmcheck.cli` registers them.

A module imports only typer and the light recorder modules at its top; the library (analysis,
review, torch, MediaPipe, Rerun) is imported inside the command that needs it, so ``--help`` stays quick.
"""
