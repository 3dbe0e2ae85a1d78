"""Studies over the stages' outputs: diagnosis, the cache study, learning curves, shipping the students."""
