# The C and C++ test programs, built as a user's project would be: against the installed package
# only (find_package in CONFIG mode, from CMAKE_PREFIX_PATH), never against the build tree.
#   cmake -S crates/robouniview-c/tests/cmake -B build -DCMAKE_PREFIX_PATH=PREFIX
#   [-DRV_SANITIZE=address]   the C program with AddressSanitizer and LeakSanitizer
cmake_minimum_required(VERSION 3.16)
project(robouniview_c_tests LANGUAGES C CXX)

# RV_EXPECT_VERSION (scripts/test-c.sh passes MAJOR.MINOR): also checks robouniviewConfigVersion.cmake.
set(RV_EXPECT_VERSION "" CACHE STRING "The robouniview version to ask find_package for")
find_package(robouniview ${RV_EXPECT_VERSION} CONFIG REQUIRED)
find_package(Threads REQUIRED)
message(STATUS "robouniview ${robouniview_VERSION} from ${robouniview_DIR}")

set(RV_SANITIZE "" CACHE STRING "Sanitizers for the C program (address: ASan with LeakSanitizer)")
set(common "${CMAKE_CURRENT_SOURCE_DIR}/../common")

add_executable(test_c_api ../c/test_c_api.c)
target_include_directories(test_c_api PRIVATE "${common}")
target_link_libraries(test_c_api PRIVATE robouniview::robouniview Threads::Threads ${CMAKE_DL_LIBS} m)
set_target_properties(test_c_api PROPERTIES C_STANDARD 99 C_STANDARD_REQUIRED ON C_EXTENSIONS OFF)
target_compile_definitions(test_c_api PRIVATE _POSIX_C_SOURCE=200809L)
target_compile_options(test_c_api PRIVATE -Wall -Wextra -Werror)

if(RV_SANITIZE)
    target_compile_options(test_c_api PRIVATE -fsanitize=${RV_SANITIZE} -fno-omit-frame-pointer -g)
    target_link_options(test_c_api PRIVATE -fsanitize=${RV_SANITIZE})
else()
    add_executable(test_cpp_api ../cpp/test_cpp_api.cpp)
    target_include_directories(test_cpp_api PRIVATE "${common}")
    # robouniview_cpp: the C library plus C++17 for the header-only wrapper.
    target_link_libraries(test_cpp_api PRIVATE robouniview::robouniview_cpp)
    target_compile_options(test_cpp_api PRIVATE -Wall -Wextra -Werror)
endif()
