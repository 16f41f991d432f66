"""Every row of every table, read the same way on SQLite and PostgreSQL: what the
PostgreSQL dump writes, and what tests compare a restored installation with.

JSON columns are read as their stored text, so a JSON ``null`` and an SQL NULL stay
apart and a value restores byte for byte.
"""

from __future__ import annotations

from collections.abc import Iterator
from typing import Any

from sqlalchemy import JSON, MetaData, Table, Text, cast, func, select
from sqlalchemy.engine import Connection
from sqlalchemy.sql.elements import ColumnElement

# Alembic's own bookkeeping: a restore makes it by migrating, a dump leaves it out.
ALEMBIC_TABLE = "alembic_version"


def reflect(connection: Connection) -> list[Table]:
    """The database's tables, parents before children (Alembic's table left out)."""
    metadata = MetaData()
    metadata.reflect(connection)
    return [t for t in metadata.sorted_tables if t.name != ALEMBIC_TABLE]


def is_json(table: Table, name: str) -> bool:
    return isinstance(table.columns[name].type, JSON)


def _selected(table: Table) -> list[ColumnElement[Any]]:
    return [
        cast(column, Text).label(column.name) if isinstance(column.type, JSON) else column
        for column in table.columns
    ]


def iter_rows(connection: Connection, table: Table, batch: int = 1000) -> Iterator[tuple[Any, ...]]:
    """The table's rows in primary-key order, streamed (a server-side cursor on
    PostgreSQL), as tuples in column order."""
    order = list(table.primary_key.columns) or list(table.columns)
    query = select(*_selected(table)).order_by(*order)
    result = connection.execution_options(yield_per=batch).execute(query)
    for row in result:
        yield tuple(row)


def count_rows(connection: Connection, table: Table) -> int:
    return int(connection.execute(select(func.count()).select_from(table)).scalar_one())


def all_rows(connection: Connection) -> dict[str, list[dict[str, Any]]]:
    """Every table's rows by column name, in primary-key order (for comparisons in
    tests and checks: it holds them all in memory)."""
    return {
        table.name: [
            dict(zip(table.c.keys(), row, strict=True)) for row in iter_rows(connection, table)
        ]
        for table in reflect(connection)
    }
