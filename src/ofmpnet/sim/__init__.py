"""A procedural traffic world that writes WOMD-compatible data: `ofmpnet simulate`.

roads (layouts, map features, lanes, movements, signals) -> agents (who, where, when) -> traffic
(batched IDM simulation) -> visibility (what the SDC's sensor sees) -> world (Scenes) -> writer
(sharded TFRecords in WOMD's layout); stats describes data sets, synthetic or real.
"""
