"""Registration: coarse rigid (FPFH + TEASER++) and fine non-rigid (BCPD / BCPD++).

Submodules: ``features``, ``teaser``, ``coarse`` (rigid); ``bcpd``, ``fine`` (non-rigid).
Import them directly; this package imports nothing heavy at import time.
"""
