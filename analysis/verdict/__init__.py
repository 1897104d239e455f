"""From stages to a verdict (thesis 5.3): actions, templates, scores and the pass/fail verdict."""
