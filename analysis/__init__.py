"""Analysis of recorded sessions: pure array code over the SESSION format (no Rerun)."""
