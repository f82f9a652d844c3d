"""Benchmarks (not tests): each prints its figures and ratios against the alternative it measures."""
