"""Review in Rerun: everything that logs a session and its results to a Rerun recording."""
