"""wavetex.client: built in a later issue."""
