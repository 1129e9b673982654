"""A procedural traffic world that writes WOMD-compatible data: `ofmpnet simulate`.

roadmap (map features, paths, routes, movements, and the builder that draws them) -> roads (layouts
and their signals) -> agents (who, where, when) -> traffic (batched IDM simulation) -> visibility (what
the SDC's sensor sees) -> world (Scenes) -> writer (sharded TFRecords in WOMD's layout); stats describes
data sets, synthetic or real.
"""
