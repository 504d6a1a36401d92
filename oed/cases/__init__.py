"""Case files (TOML) into the core's objects: `case` reads a case and its ``[design]`` table into a `Case`
and a `DesignSpec`; `validate` holds the checks of single values, each failure one `InputError` naming the
field. The published cases themselves are the TOML files under ``cases/`` at the top of the repository."""
