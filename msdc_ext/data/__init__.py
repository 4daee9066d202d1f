"""Data layer: file formats of the stereo benchmarks (more to come: datasets, synthetic pairs)."""
