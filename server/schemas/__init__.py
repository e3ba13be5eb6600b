"""API schemas (pydantic), separate from the ORM classes: `<Thing>Create`, `<Thing>Update`, `<Thing>Public`."""
