"""Calibrating the twin from a machine's bus log: the log decoded and converted
(:mod:`~quadcrawler.calibration.log`, :mod:`~quadcrawler.calibration.convert`), the
test plan and its player (:mod:`~quadcrawler.calibration.plan`), the fit
(:mod:`~quadcrawler.calibration.fit`).
"""
