"""Data layer: the benchmarks' file formats (io), their datasets and the procedural synthetic pairs
(datasets, synthetic), and the training transforms."""
