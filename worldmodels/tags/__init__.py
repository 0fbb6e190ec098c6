"""The experiment tags: one TOML file per experiment of the thesis, in folders by game (`dtc/`,
`cr0/`, `ptc/`, their `-quick` twins, `smoke/`), and the program `python -m worldmodels.tags` that
lists them. The files' format, and how they are read and checked, is `worldmodels.core.tags`'s."""
