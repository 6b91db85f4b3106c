"""wavetex.shaders: built in a later issue."""
