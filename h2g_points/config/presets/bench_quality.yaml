# tools/benchmark_quality.py: every run of the quality tables (many runs: shorter than the paper's).
base: demo
eval:
  max_recall_views: 2
