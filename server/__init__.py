"""wavetex.server: built in a later issue."""
