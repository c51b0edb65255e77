"""Training and evaluation harness."""
