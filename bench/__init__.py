"""The benchmarks behind ``telestitch bench``, apart from the product's packages: each prints a
table of measured figures and its PASS/FAIL verdicts.

``align``, ``stitch`` and ``drive`` measure :mod:`stitching` on rendered rigs and real pairs;
``serve`` and ``safety`` start a real ``telestitch serve`` and measure it from outside, through
a real Chromium and real sockets. Neither :mod:`stitching` nor :mod:`server` imports them.
"""
