# The boards' C firmware (docs/firmware_sim.md, "The C firmware"). `make` builds the
# Linux program and the tests; `make check` runs the unit and vector tests, their
# ASan+UBSan build and a bounded fuzz run. gcc from the machine; clang for libFuzzer.
CC ?= gcc
CLANG ?= $(shell command -v clang-14 || command -v clang)
PYTHON ?= $(shell test -x ../.venv/bin/python && echo ../.venv/bin/python || echo python3)
FUZZ_SECONDS ?= 20
B := build
WARN := -std=c99 -Wall -Wextra -Wpedantic -Werror
CFLAGS ?= -O2 -g
INC := -Igen -Isrc -Ilinux -I$(B)
# the protocol core: no floating point (the compiler refuses any FP register use)
NOFP := $(if $(filter x86_64 aarch64,$(shell uname -m)),-mgeneral-regs-only,)
SAN := -O1 -g -fsanitize=address,undefined -fno-sanitize-recover=all -fno-omit-frame-pointer

CORE_SRC := src/pg_e2e.c src/pg_frame.c src/pg_board.c
GEN_SRC := gen/proxgate.c
CORE_OBJ := $(B)/pg_e2e.o $(B)/pg_frame.o $(B)/pg_board.o $(B)/proxgate.o
HDR := $(wildcard src/*.h gen/*.h linux/*.h)

.PHONY: all check test sanitize fuzz clean regen
all: $(B)/proxgate-board $(B)/test_firmware $(B)/test_firmware_san $(B)/fuzz_command_rand

$(B):
	mkdir -p $(B)

$(B)/pg_%.o: src/pg_%.c $(HDR) | $(B)
	$(CC) $(WARN) $(CFLAGS) $(NOFP) $(INC) -c $< -o $@

$(B)/proxgate.o: gen/proxgate.c gen/proxgate.h | $(B)
	$(CC) $(WARN) $(CFLAGS) $(INC) -c $< -o $@

$(B)/libpgcore.a: $(CORE_OBJ)
	ar rcs $@ $^

LINUX_SRC := linux/proxgate_board.c linux/pg_socketcan.c linux/pg_canhub.c
$(B)/proxgate-board: $(LINUX_SRC) $(B)/libpgcore.a $(HDR)
	$(CC) $(WARN) $(CFLAGS) $(INC) $(LINUX_SRC) $(B)/libpgcore.a -o $@

$(B)/vectors.h: ../protocol/test_vectors.json tools/vectors_to_c.py | $(B)
	$(PYTHON) tools/vectors_to_c.py $< $@

$(B)/test_firmware: tests/test_firmware.c $(B)/vectors.h $(B)/libpgcore.a
	$(CC) $(WARN) $(CFLAGS) $(INC) tests/test_firmware.c $(B)/libpgcore.a -o $@

$(B)/test_firmware_san: tests/test_firmware.c $(B)/vectors.h $(CORE_SRC) $(GEN_SRC) $(HDR)
	$(CC) $(WARN) $(SAN) $(INC) tests/test_firmware.c $(CORE_SRC) $(GEN_SRC) -o $@

$(B)/fuzz_command_rand: tests/fuzz_command.c $(CORE_SRC) $(GEN_SRC) $(HDR) | $(B)
	$(CC) $(WARN) $(SAN) -DPG_FUZZ_MAIN $(INC) tests/fuzz_command.c $(CORE_SRC) $(GEN_SRC) -o $@

$(B)/fuzz_command: tests/fuzz_command.c $(CORE_SRC) $(GEN_SRC) $(HDR) | $(B)
	@test -n "$(CLANG)" || { echo "fuzz: no clang (apt-get install clang-14 libclang-rt-14-dev; scripts/setup does)" >&2; exit 1; }
	$(CLANG) $(WARN) -O1 -g -fsanitize=fuzzer,address,undefined $(INC) tests/fuzz_command.c $(CORE_SRC) $(GEN_SRC) -o $@

test: $(B)/test_firmware
	$(B)/test_firmware

sanitize: $(B)/test_firmware_san
	$(B)/test_firmware_san

fuzz: $(B)/fuzz_command
	mkdir -p $(B)/corpus
	$(B)/fuzz_command -max_total_time=$(FUZZ_SECONDS) -seed=1 -print_final_stats=1 $(B)/corpus

check: test sanitize fuzz

# regenerate gen/ from the DBC (tests/test_firmware_c.py checks it is current)
regen:
	../.venv/bin/cantools generate_c_source --no-floating-point-numbers -o gen ../protocol/proxgate.dbc

clean:
	rm -rf $(B)
