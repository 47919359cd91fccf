# cmake -P: install the SDK into PREFIX, then build the consumer project against it (only
# CMAKE_PREFIX_PATH points at the SDK: no path into the source or build tree is given).
function(run)
  execute_process(COMMAND ${ARGV} RESULT_VARIABLE rc)
  if(NOT rc EQUAL 0)
    message(FATAL_ERROR "failed (${rc}): ${ARGV}")
  endif()
endfunction()
file(REMOVE_RECURSE "${PREFIX}" "${CONSUMER_BUILD}")
run("${CMAKE_COMMAND}" --install "${BUILD_DIR}" --prefix "${PREFIX}")
run("${CMAKE_COMMAND}" -S "${CONSUMER}" -B "${CONSUMER_BUILD}" -G "${GENERATOR}"
    "-DCMAKE_PREFIX_PATH=${PREFIX}" "-DDOC=${DOC}")
run("${CMAKE_COMMAND}" --build "${CONSUMER_BUILD}")
