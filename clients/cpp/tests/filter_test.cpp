// PoseFilter against the shared vectors (clients/vectors/filter.json, written by generate.py from
// pepnet/filter.py): every stream gives the reference's poses to 1e-12, and the refusals name the
// field and the rule as the other SDKs do.
#include <gtest/gtest.h>

#include <cmath>
#include <fstream>
#include <limits>
#include <nlohmann/json.hpp>
#include <pepnet_client/filter.hpp>
#include <stdexcept>
#include <string>

namespace {

using nlohmann::json;

const json& vectors() {
  static const json v = json::parse(std::ifstream(std::string(PEPNET_VECTORS) + "/filter.json"));
  return v;
}

template <std::size_t K>
void expect_near(const std::array<double, K>& got, const json& want, const std::string& what) {
  for (std::size_t i = 0; i < K; ++i) EXPECT_NEAR(got[i], want[i].get<double>(), 1e-12) << what << "[" << i << "]";
}

TEST(Filter, EveryCaseGivesTheReferencesPoses) {
  ASSERT_GE(vectors()["cases"].size(), 7u);
  for (const json& c : vectors()["cases"]) {
    const json& p = c["params"];
    pepnet::PoseFilter f({p["min_cutoff"], p["beta"], p["d_cutoff"], p["reset_gap_us"]});
    for (std::size_t i = 0; i < c["t_us"].size(); ++i) {
      const auto [x, q] = f.update(c["t_us"][i], c["translation"][i], c["quaternion"][i]);
      const std::string at = c["name"].get<std::string>() + " pose " + std::to_string(i);
      expect_near(x, c["out_translation"][i], at + " translation");
      expect_near(q, c["out_quaternion"][i], at + " quaternion");
      expect_near(pepnet::euler_xyz(q), c["out_euler"][i], at + " euler");
    }
  }
}

TEST(Filter, RefusesWhatTheVectorsRefuse) {
  int checked = 0;
  for (const json& r : vectors()["refusals"]) {
    if (r["translation"].size() != 3 || r["quaternion"].size() != 4) continue;  // std::array holds 3 and 4
    try {
      pepnet::PoseFilter().update(0, r["translation"], r["quaternion"]);
      ADD_FAILURE() << r["name"];
    } catch (const std::invalid_argument& err) {
      EXPECT_EQ(std::string(err.what()).rfind(r["error"].get<std::string>() + ", got ", 0), 0u) << err.what();
      ++checked;
    }
  }
  EXPECT_GE(checked, 1);
}

TEST(Filter, RefusesBadParametersAndValues) {
  EXPECT_THROW(pepnet::PoseFilter({0.0}), std::invalid_argument);
  try {
    pepnet::PoseFilter({4.0, -1.0});
    ADD_FAILURE();
  } catch (const std::invalid_argument& err) {
    EXPECT_STREQ(err.what(), "beta: must be >= 0, got -1");
  }
  const double nan = std::numeric_limits<double>::quiet_NaN();
  EXPECT_THROW(pepnet::PoseFilter().update(0, {0.0, nan, 0.0}, {0, 0, 0, 1}), std::invalid_argument);
}

TEST(Filter, ApplyKeepsTheWindowsFieldsAndSetsTheEulerAngles) {
  pepnet::PoseFilter f;
  pepnet::Pose a{7, 1000, {0, 0, 0}, {0, 0, 0, 1}, {0, 0, 0}, 11, 12, 3};
  pepnet::Pose b{8, 2500, {0.1, 0, 0}, {0, 0, std::sin(0.1), std::cos(0.1)}, {9, 9, 9}, 21, 22, 4};
  f.apply(a);
  const pepnet::Pose out = f.apply(b);
  EXPECT_EQ(out.seq, 8u);
  EXPECT_EQ(out.compute_us, 21u);
  EXPECT_GT(out.translation[0], 0.0);
  EXPECT_LT(out.translation[0], 0.1);
  EXPECT_GT(out.euler[2], 0.0);
  EXPECT_LT(out.euler[2], 0.2);
  EXPECT_EQ(out.euler, pepnet::euler_xyz(out.quaternion));
}

}  // namespace
