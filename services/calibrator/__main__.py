"""python -m services.calibrator"""
import logging
import sys

from services.calibrator.service import CalibratorService
from services.calibrator.settings import CalibratorSettings
from spine.bus import Bus
from spine.settings import CommonSettings, settings_or_exit


def main() -> int:
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(message)s")
    common = settings_or_exit("calibrator", CommonSettings)
    settings = settings_or_exit("calibrator", CalibratorSettings)
    bus = Bus.open("calibrator", common)
    service = CalibratorService(bus, settings).start()
    print("calibrator: replaying the event log", flush=True)
    bus.run_forever(on_stop=service.stop)
    return 0


sys.exit(main())
