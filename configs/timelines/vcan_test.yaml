# Timeline of the SocketCAN HIL test (tests/test_firmware_vcan.py): every board present,
# a person approaching board 3, metal at board 7, a CRC fault on board 5 and a reboot of
# board 9 that the reader must see.
duration_s: 6
boards:
  3:
    - {t: 0.0, distance_mm: null, material: none}
    - {t: 1.0, distance_mm: 190, material: human}
    - {t: 4.0, distance_mm: 20, material: human}
  7:
    - {t: 0.0, distance_mm: 10, material: metal}
faults:
  - {board: 5, kind: bad-crc, at_s: 2.0, duration_s: 1.0}
  - {board: 9, kind: reboot, at_s: 3.0}
