"""Datasets out of the store and back: MCAP files that open in Foxglove (``mcap_writer``),
read back exactly (``mcap_reader``, ``importer``) or trained from directly (``dataset``)."""
