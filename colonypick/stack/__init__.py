"""The stack on one machine: `colonypick up`, `colonypick run` and `colonypick demo`.

`up` runs the router and every service under one supervisor; `demo` is the simulated station
picking a plate, scored against the scene's truth. Not a service: these start, drive and stop the
services from outside.
"""
