import sys

from event_log.service import main

sys.exit(main())
