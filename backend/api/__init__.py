"""HTTP API: dependencies (``deps``) and one router per resource (``routes``), all under ``/api/v1``."""
