"""The depth-camera point-cloud collision monitor and its self-filter (issue 4)."""
