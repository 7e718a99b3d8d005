"""A study's data as a dataset others can load (``prefstudy release``): Parquet tables of every labelled pair with
both segments' arrays, a Minari export of the segments' trajectories, the clips by content hash (optional), salted
participant hashes, and a dataset card."""
