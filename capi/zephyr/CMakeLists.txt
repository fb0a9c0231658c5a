# Zephyr module snippet (zephyr/module.yml): links the C API's static library and its header.
# The library is built by cargo for the application's core, or taken prebuilt from
# -DECA_GRASP_LIB=/path/to/libeca_grasp_capi.a. (Not built in this repository's CI: the
# Zephyr SDK is not installed there.)
if(CONFIG_ECA_GRASP)
  set(ECA_GRASP_ROOT ${CMAKE_CURRENT_LIST_DIR}/../..)
  if(NOT ECA_GRASP_LIB)
    if(CONFIG_CPU_CORTEX_M55)
      set(ECA_GRASP_TRIPLE thumbv8m.main-none-eabihf)
      set(ECA_GRASP_CPU cortex-m55)
    elseif(CONFIG_CPU_CORTEX_M33)
      set(ECA_GRASP_TRIPLE thumbv8m.main-none-eabihf)
      set(ECA_GRASP_CPU cortex-m33)
    elseif(CONFIG_CPU_CORTEX_M7)
      set(ECA_GRASP_TRIPLE thumbv7em-none-eabihf)
      set(ECA_GRASP_CPU cortex-m7)
    elseif(CONFIG_CPU_CORTEX_M4)
      set(ECA_GRASP_TRIPLE thumbv7em-none-eabihf)
      set(ECA_GRASP_CPU cortex-m4)
    else()
      message(FATAL_ERROR "eca-grasp: no Rust target for this core; set ECA_GRASP_LIB")
    endif()
    set(ECA_GRASP_CARGO_DIR ${CMAKE_BINARY_DIR}/eca-grasp-cargo)
    set(ECA_GRASP_LIB ${ECA_GRASP_CARGO_DIR}/${ECA_GRASP_TRIPLE}/release/libeca_grasp_capi.a)
    # Runs on every build; cargo itself decides whether anything changed.
    add_custom_target(eca_grasp_cargo
      COMMAND ${CMAKE_COMMAND} -E env
        RUSTFLAGS=-Ctarget-cpu=${ECA_GRASP_CPU}
        CARGO_TARGET_DIR=${ECA_GRASP_CARGO_DIR}
        CARGO_PROFILE_RELEASE_LTO=fat
        CARGO_PROFILE_RELEASE_CODEGEN_UNITS=1
        CARGO_PROFILE_RELEASE_PANIC=abort
        cargo build --release -p eca-grasp-capi --target ${ECA_GRASP_TRIPLE}
      WORKING_DIRECTORY ${ECA_GRASP_ROOT}
      BYPRODUCTS ${ECA_GRASP_LIB}
      USES_TERMINAL)
  endif()
  add_library(eca_grasp STATIC IMPORTED GLOBAL)
  set_target_properties(eca_grasp PROPERTIES IMPORTED_LOCATION ${ECA_GRASP_LIB})
  if(TARGET eca_grasp_cargo)
    add_dependencies(eca_grasp eca_grasp_cargo)
  endif()
  zephyr_include_directories(${CMAKE_CURRENT_LIST_DIR}/../include)
  zephyr_link_libraries(eca_grasp)
endif()
