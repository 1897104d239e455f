"""The analysis pipeline: step context, frame sets, the runner, batch analysis, live analysis and their benchmark."""
