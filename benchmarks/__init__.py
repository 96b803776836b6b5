"""Speed and memory scripts; each prints ratios against a baseline it also runs."""
