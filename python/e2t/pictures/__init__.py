"""Pictures: a stored session's plot and a store's summary (`plot`, matplotlib), and
MyoHand rendered offscreen from a stored session (`render`, MuJoCo). Each needs the
`plot` extra; nothing is imported until asked for."""
