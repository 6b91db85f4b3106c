"""Checking the decoders: the float64 reference walk and its per-point error bound
(:mod:`wavetex.check.reference`), ``wavetex validate`` (:mod:`wavetex.check.validate`:
numpy, ONNX and GLSL against float64) and the numerical stress cases
(:mod:`wavetex.check.stress`). It stands on the encoder and, for the GLSL check, the
client's quad renderer; nothing below it imports it."""
