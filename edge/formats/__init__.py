"""File formats: the raw MCAP recording and the summary records (docs/formats/)."""
