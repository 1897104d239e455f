"""Action similarity (thesis 3.3): motion data, features, the Siamese Transformer and its evaluation."""
