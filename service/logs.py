"""Logging set-up shared by the API, the workers and the CLI: no patient data in any log.

pydicom's warnings and its ``pydicom`` logger print damaged element values, which can contain a
patient's name or id; both are silenced. Our own log lines name images and jobs by id only.
"""

import logging
import warnings


def configure_logging(level: int = logging.INFO) -> None:
    logging.basicConfig(level=level, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    logging.getLogger("alembic").setLevel(logging.WARNING)
    logging.getLogger("pydicom").setLevel(logging.ERROR)
    logging.getLogger("pydicom").propagate = False
    warnings.filterwarnings("ignore", module="pydicom")
    warnings.filterwarnings("ignore", module="highdicom")
