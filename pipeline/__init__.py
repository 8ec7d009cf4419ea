"""The pipeline stages on a shot folder (no Zenoh): the nodes and the offline commands call these."""
