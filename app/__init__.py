"""The application: the `bjot` command, the mission launcher, the run report and network namespaces.

It sits above every role (edge, robot, scanner); nothing below imports it (see [tool.importlinter]).
"""
