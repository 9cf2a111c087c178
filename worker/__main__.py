"""``python -m worker``: a Celery worker process (what ``registrar worker`` runs)."""

import sys

from worker.celery_app import main

main(sys.argv[1:])
