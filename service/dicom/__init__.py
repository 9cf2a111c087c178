"""DICOM networking adapters: the storage SCP, STOW-RS parsing and received instances → image records."""
