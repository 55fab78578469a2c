"""Benchmarks behind ``telestitch bench``: each prints a table of measured figures."""
