#-----------------------------------------------------------------------------
# The FractureReduction scripted module, and the fracture_reduction Python package it imports.
#
# The source tree keeps the package's parts in the design's folders (Logic/, Widgets/, Resources/ and
# this folder, mapped to fracture_reduction.* by pyproject.toml). A Slicer build copies them into
# <qt-scripted-modules>/fracture_reduction/ with the same mapping, so that `import fracture_reduction`
# works in Slicer's Python; the module's .ui and icon go to <qt-scripted-modules>/Resources/, where
# Slicer's resourcePath() looks. Third-party packages the logic needs beyond Slicer's own (cma,
# itk-elastix, matplotlib) are pip-installed on first use, after asking.
set(MODULE_NAME FractureReduction)
set(SOURCE_ROOT ${CMAKE_CURRENT_SOURCE_DIR}/..)

set(MODULE_PYTHON_SCRIPTS
  ${MODULE_NAME}.py
  )

slicerMacroBuildScriptedModule(
  NAME ${MODULE_NAME}
  SCRIPTS ${MODULE_PYTHON_SCRIPTS}
  WITH_GENERIC_TESTS
  )

# Copy a folder's files matching the patterns (ARGN) into the package folder ``package`` of the
# build tree (to run from the build folder) and of the install tree (the packaged extension).
function(fracture_reduction_package package folder)
  set(match_args)
  foreach(pattern IN LISTS ARGN)
    list(APPEND match_args PATTERN "${pattern}")
  endforeach()
  set(skip PATTERN "__pycache__" EXCLUDE PATTERN "CMakeLists.txt" EXCLUDE)
  file(COPY ${folder}/ DESTINATION ${CMAKE_BINARY_DIR}/${Slicer_QTSCRIPTEDMODULES_LIB_DIR}/${package}
    FILES_MATCHING ${match_args} ${skip})
  install(DIRECTORY ${folder}/ DESTINATION ${Slicer_INSTALL_QTSCRIPTEDMODULES_LIB_DIR}/${package}
    COMPONENT RuntimeLibraries FILES_MATCHING ${match_args} ${skip})
endfunction()

fracture_reduction_package(fracture_reduction ${CMAKE_CURRENT_SOURCE_DIR} "*.py")
fracture_reduction_package(fracture_reduction/logic ${SOURCE_ROOT}/Logic "*.py")
fracture_reduction_package(fracture_reduction/widgets ${SOURCE_ROOT}/Widgets "*.py")
fracture_reduction_package(fracture_reduction/resources ${SOURCE_ROOT}/Resources
  "*.py" "*.json" "*.vtp" "*.nii.gz" "*.txt" "*.ui" "*.png")

# the module's own resources, where ScriptedLoadableModule's resourcePath() looks
set(MODULE_RESOURCES
  UI/${MODULE_NAME}.ui
  Icons/${MODULE_NAME}.png
  )
foreach(resource ${MODULE_RESOURCES})
  get_filename_component(subfolder ${resource} DIRECTORY)
  file(COPY ${SOURCE_ROOT}/Resources/${resource}
    DESTINATION ${CMAKE_BINARY_DIR}/${Slicer_QTSCRIPTEDMODULES_LIB_DIR}/Resources/${subfolder})
  install(FILES ${SOURCE_ROOT}/Resources/${resource}
    DESTINATION ${Slicer_INSTALL_QTSCRIPTEDMODULES_LIB_DIR}/Resources/${subfolder}
    COMPONENT RuntimeLibraries)
endforeach()
