"""Case files (TOML) into the core's objects: `case` reads a case into a `Case` (its ``[design]`` and ``[online]``
tables in typed parts, `design_table` and `online_table`) and a `DesignSpec`; the checks of single values, each failure one `InputError` naming the field, are
`oed.core.validate` (the core checks its own values with them, so they stand below every room). The published cases themselves are the TOML files under ``cases/`` at the top of the repository."""
