# Zephyr module description: this repository as a Zephyr module (west.yml: see README.md,
# "The C API in a Zephyr application"). Its CMake snippet builds the C API's static library
# (capi/, `cargo build`) for the application's core and links it with its header.
name: eca-grasp
build:
  cmake: capi/zephyr
  kconfig: capi/zephyr/Kconfig
