"""`colonypick view`: the live web page of a station (server.py, static/)."""
