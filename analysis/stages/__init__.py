"""Assembly stages (thesis 3.2): decoding the timeline, inference, datasets, training and evaluation."""
