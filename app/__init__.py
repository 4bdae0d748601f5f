"""The application: the `bjot` command, the mission launcher, the run report, network namespaces and the role
registry.

It sits above every role (edge, robot, scanner) and the experiments; nothing below imports it (see
[tool.importlinter] in pyproject.toml). Its modules are entry points, imported by name: `app.cli`,
`app.launcher`, `app.report`, `app.netns`, `app.roles`.
"""

__all__: list[str] = []
