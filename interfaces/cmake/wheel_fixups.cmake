# Injected with -DCMAKE_PROJECT_INCLUDE by mdp_planner/tools/build_interfaces.py.
# The ROS 2 Jazzy wheels on PyPI were built in a manylinux image, and their exported
# *__rosidl_generator_py targets still name that image's Python and NumPy include
# folders (/opt/python/cp311-cp311/...). CMake refuses to generate with an imported target
# whose include folder does not exist, so at the end of the configure step drop the folders
# that are missing here; the package's own Python/NumPy includes come from FindPython3.
function(_mdp_drop_missing_include_dirs)
  get_directory_property(_targets IMPORTED_TARGETS)
  foreach(_target IN LISTS _targets)
    get_target_property(_dirs ${_target} INTERFACE_INCLUDE_DIRECTORIES)
    if(NOT _dirs)
      continue()
    endif()
    set(_kept)
    foreach(_dir IN LISTS _dirs)
      if(_dir MATCHES "^\\$<" OR EXISTS "${_dir}")
        list(APPEND _kept "${_dir}")
      endif()
    endforeach()
    if(NOT _kept STREQUAL _dirs)
      set_target_properties(${_target} PROPERTIES INTERFACE_INCLUDE_DIRECTORIES "${_kept}")
    endif()
  endforeach()
endfunction()
cmake_language(DEFER DIRECTORY "${CMAKE_SOURCE_DIR}" CALL _mdp_drop_missing_include_dirs)
