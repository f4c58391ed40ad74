"""The world model's evaluation (``physmani-ms wm-eval``, paper Table 2): recorded streams, the
simulator's ground truth, the forecast metrics and their bounds, the online FreeGave baseline,
LPIPS, and the reports."""
