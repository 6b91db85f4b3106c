"""wavetex.encoder: Haar transform, tree, .wct container, reference decoder and CLI."""
