"""Command-line tools: training, rendering runs."""
