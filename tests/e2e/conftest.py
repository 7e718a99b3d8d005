from tests.server.conftest import db_url, pg_template  # noqa: F401  (the same real databases)
