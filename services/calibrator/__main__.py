"""python -m services.calibrator"""
import logging
import sys

from services.calibrator.service import CalibratorService
from services.calibrator.settings import CalibratorSettings
from spine.bus import Bus


def main() -> int:
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(message)s")
    bus = Bus.open("calibrator")
    service = CalibratorService(bus, CalibratorSettings()).start()
    print("calibrator: replaying the event log", flush=True)
    bus.run_forever(on_stop=service.stop)
    return 0


sys.exit(main())
