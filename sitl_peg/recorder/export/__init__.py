"""Log export: tables for pandas (:func:`read_tables`, CSV/Parquet folders) and ULog for PX4 tools."""

from sitl_peg.recorder.export.tables import ExportError, read_table, read_tables

__all__ = ["ExportError", "read_table", "read_tables"]
