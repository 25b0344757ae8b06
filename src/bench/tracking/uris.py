"""Tracking URIs: refuse one that cannot work before anything trains (with the fix), and say where
a run is shown (the `mlflow ui` command and the page's link)."""

from __future__ import annotations

import os
import urllib.error
import urllib.request
from pathlib import Path

import sqlalchemy
from mlflow.store.db.db_types import DATABASE_ENGINES

from bench.config.identity import redact
from bench.errors import ConfigError

# The stores MLflow opens besides its databases (DATABASE_ENGINES, each with an optional +driver).
OTHER_SCHEMES = ("http", "https", "file", "databricks", "databricks-uc", "uc")
# How long a database check waits for a server before calling it unreachable (MLflow itself retries
# for about 2 minutes); each driver names the setting its own way.
CONNECT_SECONDS = 10
CONNECT_ARGS = {"postgresql": {"connect_timeout": CONNECT_SECONDS}, "mysql": {"connect_timeout": CONNECT_SECONDS}, "mssql": {"timeout": CONNECT_SECONDS}}
# The servers' words (PostgreSQL's, MySQL's) for a login they refuse and for a database they lack.
REFUSED_LOGIN = ("password authentication failed", "no password supplied", "role \"", "Access denied for user")
NO_DATABASE = ("database \"", "Unknown database")


def check_uri(uri: str) -> None:
    """Refuse a URI that cannot work, fast and with the fix, before anything is trained."""
    scheme = uri.partition("://")[0].partition("+")[0] if "://" in uri else ""
    if scheme and scheme not in DATABASE_ENGINES and scheme not in OTHER_SCHEMES:
        raise ConfigError(
            f"tracking.uri={redact(uri)} has a scheme MLflow does not store runs in ({scheme}://): use sqlite:///mlflow.db, "
            "http://HOST:PORT (an MLflow server) or a database such as postgresql+psycopg://USER@HOST:PORT/DB"
        )
    if scheme in DATABASE_ENGINES and scheme != "sqlite":
        check_database(uri)
    elif scheme in ("http", "https"):
        try:  # without user:password@, which urllib cannot parse and which must not be shown
            urllib.request.urlopen(redact(uri).rstrip("/") + "/health", timeout=5).close()
        except (urllib.error.URLError, OSError) as error:
            reason = getattr(error, "reason", error)
            raise ConfigError(
                f"tracking.uri={redact(uri)} is unreachable ({reason}): start the MLflow server or use tracking.uri=sqlite:///mlflow.db"
            ) from None
    elif uri.startswith("sqlite:///"):
        folder = Path(uri[len("sqlite:///") :]).expanduser().resolve().parent
        if not folder.is_dir():
            raise ConfigError(f"tracking.uri={uri}: folder {folder} does not exist; create it or point tracking.uri elsewhere")
    elif uri.startswith("file:") or "://" not in uri:
        if not os.environ.get("MLFLOW_ALLOW_FILE_STORE"):
            raise ConfigError(
                f"tracking.uri={uri} is MLflow's retired file store: use tracking.uri=sqlite:///mlflow.db "
                "(or set MLFLOW_ALLOW_FILE_STORE=true to keep using it)"
            )


def check_database(uri: str) -> None:
    """Connect once, within CONNECT_SECONDS, and name what failed: the driver, the server, the login
    or the database (MLflow would retry for 2 minutes and end in SQLAlchemy's traceback)."""
    shown = redact(uri)
    try:
        url = sqlalchemy.engine.make_url(uri)
        shown = url.render_as_string(hide_password=True)  # the user stays: which login failed
        engine = sqlalchemy.create_engine(url, connect_args=CONNECT_ARGS.get(url.get_backend_name(), {}))
    except (sqlalchemy.exc.ArgumentError, sqlalchemy.exc.NoSuchModuleError, ImportError) as error:
        name = getattr(error, "name", None) or str(error).splitlines()[0]
        raise ConfigError(
            f"tracking.uri={shown}: its driver is not installed ({name}): install it, or name an installed one, "
            "e.g. postgresql+psycopg://USER@HOST:PORT/DB (pip install -e '.[server]')"
        ) from None
    try:
        engine.connect().close()
    except sqlalchemy.exc.DBAPIError as error:
        cause = " ".join(str(error.orig).split())
        cause = cause.replace(url.password, "***") if url.password else cause
        if any(words in cause for words in REFUSED_LOGIN):
            fix = "check the user and password in the URI (a password may also come from ~/.pgpass or PGPASSWORD)"
            raise ConfigError(f"tracking.uri={shown}: the server refused the login ({cause}): {fix}") from None
        if any(words in cause for words in NO_DATABASE):
            fix = f"create it (createdb -h {url.host} -p {url.port} {url.database}) or name one that exists"
            raise ConfigError(f"tracking.uri={shown}: the server has no database {url.database} ({cause}): {fix}") from None
        fix = "start the database server, check its host and port, or use tracking.uri=sqlite:///mlflow.db"
        raise ConfigError(f"tracking.uri={shown} is unreachable ({cause}): {fix}") from None
    finally:
        engine.dispose()


def ui_command(uri: str) -> str:
    """The `mlflow ui` command that shows runs of `uri`, with an absolute path for SQLite."""
    if uri.startswith("sqlite:///"):
        uri = "sqlite:///" + str(Path(uri[len("sqlite:///") :]).expanduser().resolve())
    return f"mlflow ui --backend-store-uri {uri}"


def ui_url(uri: str, experiment_id: str, run_id: str | None = None) -> str:
    """The MLflow UI's page of a run (or of the experiment's runs) for a store at `uri`: the
    server's own address, or `mlflow ui`'s default one for a SQLite file. MLflow 3.18's UI picks
    its workflow (GenAI, the default, or Model training) per browser, not per experiment kind; the
    link asks for Model training."""
    base = redact(uri).rstrip("/") if uri.startswith(("http://", "https://")) else "http://127.0.0.1:5000"
    return f"{base}/#/experiments/{experiment_id}/runs" + (f"/{run_id}" if run_id else "") + "?workflowType=machine_learning"


def where_to_view(uri: str, experiment_id: str, run_id: str | None = None) -> str:
    """'mlflow ui ..., then open URL' for a SQLite file; the URL alone for a server."""
    url = ui_url(uri, experiment_id, run_id)
    return url if uri.startswith(("http://", "https://")) else f"{ui_command(uri)}, then open {url}"
