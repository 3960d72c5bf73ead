"""`rig study`: models compared across folds (by experiment) and seeds, and the offsets explained.

- `rig.study.runs`: the run matrix and its cached, resumable, parallel runner;
- `rig.study.worker`: one run in its own process (`rig train`, then the held-out fold);
- `rig.study.report`: study.md, study.json and the figures from the finished runs;
- `rig.study.recipes`: the standard mock studies and their recorded datasets;
- `rig.study.labels`, `rig.study.images`, `rig.study.oracle`: the labels and the depth maps
  against the mock's truth file, and the offsets a p-frame window cannot avoid on the mock's
  viscoelastic world (docs/study.md).
"""
