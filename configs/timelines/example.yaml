# Example firmware-sim timeline (docs/firmware_sim.md): a person walks up to board 3,
# a metal part sits near board 7, and a few faults for the gateway to catch.
#   proxgate firmware-sim --can virtual:demo --timeline configs/timelines/example.yaml
duration_s: 10
boards:
  3:
    - {t: 0.0, distance_mm: null, material: none}
    - {t: 1.0, distance_mm: 250, material: human}    # outside the 200 mm field: nothing
    - {t: 2.0, distance_mm: 180, material: human}
    - {t: 4.0, distance_mm: 40, material: human}
    - {t: 6.0, distance_mm: 150, material: human}
    - {t: 7.0, distance_mm: null, material: none}
  7:
    - {t: 0.0, distance_mm: 60, material: metal}
    - {t: 5.0, distance_mm: 10, material: metal}
  10:
    - {t: 0.0, distance_mm: 30, material: plastic}
faults:
  - {board: 5, kind: silent, at_s: 2.0, duration_s: 3.0}
  - {board: 9, kind: reboot, at_s: 4.0}
  - {board: 2, kind: sensor-error, at_s: 6.0, duration_s: 1.0, flag: ind_watchdog}
temperature:
  all: [{t: 0, celsius: 25}, {t: 10, celsius: 26}]
