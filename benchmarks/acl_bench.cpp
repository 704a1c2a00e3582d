// acl_bench: time per pose of ACL's decompression of a transform clip (a binary
// `.acl` file as written by `acl_compressor -out=FILE.acl`).
//
// Usage: acl_bench IN.acl N [REPEAT]
//
// Draws N times uniformly in [0, duration] (splitmix64 with the seed of
// src/libgeoanim/bench.c), then for each time seeks a
// `acl::decompression_context<acl::default_transform_decompression_settings>`
// there with `sample_rounding_policy::none` (interpolation between the two
// nearest samples) and decompresses every track into a float pose through the
// `pose_writer` below (default sub-tracks come from the bind pose of the track
// descriptions, as in acl_dump.cpp).  The loop runs REPEAT times (default 5);
// prints the best in wall time as "ns_per_pose X" and in the process's CPU time
// (std::clock) as "cpu_ns_per_pose X", with "tracks J", "samples F" and a
// checksum of the poses.
//
// Exit status: 0 success, 1 bad input.
//
// Built by benchmarks/bench_sample.py: g++ -O2 -std=c++11 -I ACL/includes
// -I ACL/external/rtm/includes acl_bench.cpp -o acl_bench

#include <acl/decompression/decompress.h>
#include <acl/core/ansi_allocator.h>
#include <acl/core/compressed_tracks.h>
#include <acl/core/floating_point_exceptions.h>
#include <acl/core/track_desc.h>
#include <acl/core/track_writer.h>

#include <rtm/quatf.h>
#include <rtm/scalarf.h>
#include <rtm/vector4f.h>

#include <chrono>
#include <cstdint>
#include <cstdio>
#include <cstdlib>
#include <cstring>
#include <ctime>
#include <vector>

namespace
{
	struct pose_writer final : public acl::track_writer
	{
		std::vector<rtm::qvvf> pose;
		std::vector<rtm::qvvf> defaults;

		explicit pose_writer(uint32_t num_tracks) : pose(num_tracks, rtm::qvv_identity()), defaults(num_tracks, rtm::qvv_identity()) {}

		static constexpr acl::default_sub_track_mode get_default_rotation_mode() { return acl::default_sub_track_mode::variable; }
		static constexpr acl::default_sub_track_mode get_default_translation_mode() { return acl::default_sub_track_mode::variable; }
		static constexpr acl::default_sub_track_mode get_default_scale_mode() { return acl::default_sub_track_mode::variable; }

		rtm::quatf RTM_SIMD_CALL get_variable_default_rotation(uint32_t track_index) const { return defaults[track_index].rotation; }
		rtm::vector4f RTM_SIMD_CALL get_variable_default_translation(uint32_t track_index) const { return defaults[track_index].translation; }
		rtm::vector4f RTM_SIMD_CALL get_variable_default_scale(uint32_t track_index) const { return defaults[track_index].scale; }

		void RTM_SIMD_CALL write_rotation(uint32_t track_index, rtm::quatf_arg0 rotation) { pose[track_index].rotation = rotation; }
		void RTM_SIMD_CALL write_translation(uint32_t track_index, rtm::vector4f_arg0 translation) { pose[track_index].translation = translation; }
		void RTM_SIMD_CALL write_scale(uint32_t track_index, rtm::vector4f_arg0 scale) { pose[track_index].scale = scale; }
	};
}

int main(int argc, char** argv)
{
	if (argc != 3 && argc != 4)
	{
		std::fprintf(stderr, "usage: acl_bench IN.acl N [REPEAT]\n");
		return 1;
	}
	const long n = std::strtol(argv[2], nullptr, 10);
	const long repeat = argc == 4 ? std::strtol(argv[3], nullptr, 10) : 5;
	if (n < 1 || repeat < 1)
	{
		std::fprintf(stderr, "acl_bench: N and REPEAT must be positive\n");
		return 1;
	}

	std::FILE* f = std::fopen(argv[1], "rb");
	if (f == nullptr)
	{
		std::fprintf(stderr, "acl_bench: cannot read %s\n", argv[1]);
		return 1;
	}
	std::vector<char> raw;
	char chunk[1 << 16];
	size_t got;
	while ((got = std::fread(chunk, 1, sizeof(chunk), f)) > 0)
		raw.insert(raw.end(), chunk, chunk + got);
	std::fclose(f);

	acl::ansi_allocator allocator;
	const size_t size = raw.size();
	char* buffer = static_cast<char*>(allocator.allocate(size, 16));	// compressed_tracks must be 16-byte aligned
	std::memcpy(buffer, raw.data(), size);
	const acl::compressed_tracks* tracks = acl::make_compressed_tracks(buffer);
	if (tracks == nullptr || tracks->get_size() != size || tracks->is_valid(true).any() || tracks->get_track_type() != acl::track_type8::qvvf)
	{
		std::fprintf(stderr, "acl_bench: %s is not a valid ACL transform track list\n", argv[1]);
		return 1;
	}

	const uint32_t num_tracks = tracks->get_num_tracks();
	pose_writer writer(num_tracks);
	for (uint32_t i = 0; i < num_tracks; ++i)
	{
		acl::track_desc_transformf desc;
		if (tracks->get_track_description(i, desc))
			writer.defaults[i] = desc.default_value;
	}

	acl::scope_disable_fp_exceptions fp_off;
	acl::decompression_context<acl::default_transform_decompression_settings> context;
	if (!context.initialize(*tracks))
	{
		std::fprintf(stderr, "acl_bench: cannot initialize the decompression context\n");
		return 1;
	}

	const float duration = tracks->get_finite_duration();
	std::vector<float> times(static_cast<size_t>(n));
	uint64_t state = 0x9E3779B97F4A7C15ull;
	for (long i = 0; i < n; ++i)
	{
		uint64_t z = (state += 0x9E3779B97F4A7C15ull);
		z = (z ^ (z >> 30)) * 0xBF58476D1CE4E5B9ull;
		z = (z ^ (z >> 27)) * 0x94D049BB133111EBull;
		z ^= z >> 31;
		times[static_cast<size_t>(i)] = float(double(z >> 11) / 9007199254740992.0 * double(duration));
	}

	double best = 1e300;
	double best_cpu = 1e300;
	double sum = 0.0;
	for (long r = 0; r < repeat; ++r)
	{
		const auto t0 = std::chrono::steady_clock::now();
		const std::clock_t c0 = std::clock();
		for (long i = 0; i < n; ++i)
		{
			context.seek(times[static_cast<size_t>(i)], acl::sample_rounding_policy::none);
			context.decompress_tracks(writer);
			sum += double(rtm::quat_get_w(writer.pose[0].rotation)) + double(rtm::vector_get_x(writer.pose[num_tracks - 1].translation));
		}
		const double dt = std::chrono::duration<double>(std::chrono::steady_clock::now() - t0).count();
		const double dc = double(std::clock() - c0) / CLOCKS_PER_SEC;
		if (dt < best)
			best = dt;
		if (dc < best_cpu)
			best_cpu = dc;
	}
	std::printf("tracks %u\nsamples %u\nns_per_pose %.3f\ncpu_ns_per_pose %.3f\nchecksum %.17g\n", num_tracks,
	            tracks->get_num_samples_per_track(), 1e9 * best / double(n), 1e9 * best_cpu / double(n), sum);
	allocator.deallocate(buffer, size);
	return 0;
}
