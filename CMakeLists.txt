cmake_minimum_required(VERSION 3.16.3...3.19.7 FATAL_ERROR)

project(FractureReduction)

#-----------------------------------------------------------------------------
# Extension meta-information
set(EXTENSION_HOMEPAGE "https://github.com/fracture-reduction/fracture-reduction")
set(EXTENSION_CATEGORY "IGT")
set(EXTENSION_CONTRIBUTORS "fracture-reduction developers")
set(EXTENSION_DESCRIPTION "Pelvic fracture reduction planning and fluoroscopy guidance by multi-body registration (after Han et al., Medical Image Analysis 2021): seed-point segmentation of the fragments, a reduction plan against an adaptive template, and 3D-2D registration for guidance.")
set(EXTENSION_ICONURL "https://raw.githubusercontent.com/fracture-reduction/fracture-reduction/main/Resources/Icons/FractureReduction.png")
set(EXTENSION_SCREENSHOTURLS "")
set(EXTENSION_DEPENDS "NA")

#-----------------------------------------------------------------------------
# Extension dependencies
find_package(Slicer REQUIRED)
include(${Slicer_USE_FILE})

#-----------------------------------------------------------------------------
# Extension modules
add_subdirectory(FractureReduction)

#-----------------------------------------------------------------------------
include(${Slicer_EXTENSION_GENERATE_CONFIG})
include(${Slicer_EXTENSION_CPACK})
