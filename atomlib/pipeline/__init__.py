"""The work of the pipeline stages (dvc.yaml), kept out of the notebooks so that they stay thin and testable.

Each stage notebook reads its parameters, calls the functions here, draws its figures with
:mod:`atomlib.figures` and writes its metrics. Stage outputs live under ``data/<stage>/``; every file is written
to a temporary name and renamed, so an interrupted stage leaves either the old file or the new one.

Sources: the ingest stage uses the paper's published dataset when the folder named in ``params.yaml``
(``ingest.published_path``, default ``data/raw``) holds it, the calibrated simulator otherwise, and records which
in ``data/ingest/ingest.json``; later stages draw the figures that the paper drew from its training data (Fig.
2a–c, 3a, S3, S6) from that source.
"""
