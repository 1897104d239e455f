"""Progress at the terminal: a bar for one long job, and one bar per analysis step (both on stderr)."""

from __future__ import annotations

import logging

import typer


def progress_bar(label: str):
    """A rich progress bar on stderr: ``label``, bar, done/total, elapsed and remaining time."""
    from rich.console import Console
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn

    return Progress(TextColumn(label), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn(), TimeRemainingColumn(), console=Console(stderr=True))


class StepReporter:
    """Draws one progress bar per analysis step at the terminal and prints each step's outcome."""

    def __init__(self) -> None:
        from rich.console import Console
        from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn

        self.console = Console(stderr=True)
        self.progress = Progress(
            TextColumn("{task.description:<12}"), BarColumn(), TextColumn("{task.completed}/{task.total}"), TimeElapsedColumn(), console=self.console
        )
        self.tasks: dict[str, int] = {}

    def step_started(self, step, reason: str) -> None:
        self.progress.start()
        self.tasks[step.name] = self.progress.add_task(step.name, total=None)
        logging.getLogger("asmcheck").info("%s: running (%s)", step.name, reason)

    def step_progress(self, step, done: int, total: int) -> None:
        self.progress.update(self.tasks[step.name], completed=done, total=total)

    def step_finished(self, step, outcome) -> None:
        if step.name in self.tasks:
            task = self.progress.tasks[self.tasks[step.name]]
            self.progress.update(self.tasks[step.name], completed=task.total or 1, total=task.total or 1)
            self.progress.stop()
        if outcome.status == "skipped":
            typer.echo(f"{step.name}: skipped ({outcome.reason})" if outcome.reason != "up to date" else f"{step.name}: up to date, skipped")
        else:
            typer.echo(f"{step.name}: done in {outcome.seconds:.2f} s ({outcome.reason})")
            for line in outcome.lines:
                typer.echo(f"  {line}")
