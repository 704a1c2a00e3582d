// acl_dump: decompress an ACL transform clip (a binary `.acl` file as written by
// `acl_compressor -out=FILE.acl`) and dump its local pose at every sample.
//
// Usage: acl_dump IN.acl OUT.bin [NUM_SAMPLES]
//
// It uses ACL's public header-only decompression API: a
// `acl::decompression_context<acl::default_transform_decompression_settings>`
// seeks to sample i at time min(i / sample_rate, duration) with
// `sample_rounding_policy::nearest` (what acl_compressor's own error
// measurement uses) and `decompress_tracks` writes every track through the
// `pose_writer` below.  Default sub-tracks (those ACL stores without samples)
// are filled from the bind pose in the clip's track descriptions
// (`default_value`); acl_compressor stores the descriptions in the file when it
// writes one with `-out`.
//
// NUM_SAMPLES (default: the number of samples ACL stores) is how many samples
// are written.  ACL's pre-processing drops the last sample of a clip whose last
// and first samples agree and marks the clip as looping (wrap); passing the
// source's frame count then also writes that last frame, which the
// decompression context reconstructs from the first sample (duration F / rate
// under wrap).
//
// OUT.bin layout (little endian):
//   char[8]   "ACLDUMP1"
//   uint32    number of tracks J
//   uint32    number of samples F
//   float64   sample rate (samples per second)
//   int32[J]  parent track index, -1 for a root
//   float64[F][J][10]  per sample and track: rotation quaternion (x, y, z, w) --
//                      ACL's component order --, translation (x, y, z),
//                      scale (x, y, z)
//
// Exit status: 0 success, 1 bad input or I/O failure.
//
// Built by benchmarks/compare_acl.py: g++ -O2 -std=c++11 -I ACL/includes
// -I ACL/external/rtm/includes acl_dump.cpp -o acl_dump

#include <acl/decompression/decompress.h>
#include <acl/core/ansi_allocator.h>
#include <acl/core/compressed_tracks.h>
#include <acl/core/floating_point_exceptions.h>
#include <acl/core/track_desc.h>
#include <acl/core/track_writer.h>

#include <rtm/quatf.h>
#include <rtm/scalarf.h>
#include <rtm/vector4f.h>

#include <cstdint>
#include <cstdio>
#include <cstdlib>
#include <cstring>
#include <vector>

namespace
{
	struct pose_writer final : public acl::track_writer
	{
		// One qvv per track, float64 in ACL's component order.
		std::vector<double> values;				// [J][10]
		std::vector<rtm::qvvf> defaults;		// bind pose per track

		explicit pose_writer(uint32_t num_tracks) : values(size_t(num_tracks) * 10, 0.0), defaults(num_tracks, rtm::qvv_identity()) {}

		static constexpr acl::default_sub_track_mode get_default_rotation_mode() { return acl::default_sub_track_mode::variable; }
		static constexpr acl::default_sub_track_mode get_default_translation_mode() { return acl::default_sub_track_mode::variable; }
		static constexpr acl::default_sub_track_mode get_default_scale_mode() { return acl::default_sub_track_mode::variable; }

		rtm::quatf RTM_SIMD_CALL get_variable_default_rotation(uint32_t track_index) const { return defaults[track_index].rotation; }
		rtm::vector4f RTM_SIMD_CALL get_variable_default_translation(uint32_t track_index) const { return defaults[track_index].translation; }
		rtm::vector4f RTM_SIMD_CALL get_variable_default_scale(uint32_t track_index) const { return defaults[track_index].scale; }

		void RTM_SIMD_CALL write_rotation(uint32_t track_index, rtm::quatf_arg0 rotation)
		{
			double* v = &values[size_t(track_index) * 10];
			v[0] = rtm::quat_get_x(rotation);
			v[1] = rtm::quat_get_y(rotation);
			v[2] = rtm::quat_get_z(rotation);
			v[3] = rtm::quat_get_w(rotation);
		}

		void RTM_SIMD_CALL write_translation(uint32_t track_index, rtm::vector4f_arg0 translation)
		{
			double* v = &values[size_t(track_index) * 10];
			v[4] = rtm::vector_get_x(translation);
			v[5] = rtm::vector_get_y(translation);
			v[6] = rtm::vector_get_z(translation);
		}

		void RTM_SIMD_CALL write_scale(uint32_t track_index, rtm::vector4f_arg0 scale)
		{
			double* v = &values[size_t(track_index) * 10];
			v[7] = rtm::vector_get_x(scale);
			v[8] = rtm::vector_get_y(scale);
			v[9] = rtm::vector_get_z(scale);
		}
	};

	bool read_whole_file(const char* path, std::vector<char>& out, acl::iallocator& allocator, char*& aligned, size_t& size)
	{
		std::FILE* f = std::fopen(path, "rb");
		if (f == nullptr)
			return false;
		char chunk[1 << 16];
		size_t n;
		while ((n = std::fread(chunk, 1, sizeof(chunk), f)) > 0)
			out.insert(out.end(), chunk, chunk + n);
		std::fclose(f);
		size = out.size();
		// compressed_tracks must be 16-byte aligned
		aligned = static_cast<char*>(allocator.allocate(size, 16));
		std::memcpy(aligned, out.data(), size);
		return true;
	}
}

int main(int argc, char** argv)
{
	if (argc != 3 && argc != 4)
	{
		std::fprintf(stderr, "usage: acl_dump IN.acl OUT.bin [NUM_SAMPLES]\n");
		return 1;
	}

	acl::ansi_allocator allocator;
	std::vector<char> raw;
	char* buffer = nullptr;
	size_t size = 0;
	if (!read_whole_file(argv[1], raw, allocator, buffer, size))
	{
		std::fprintf(stderr, "acl_dump: cannot read %s\n", argv[1]);
		return 1;
	}

	const acl::compressed_tracks* tracks = acl::make_compressed_tracks(buffer);
	if (tracks == nullptr || tracks->get_size() != size || tracks->is_valid(true).any())
	{
		std::fprintf(stderr, "acl_dump: %s is not a valid ACL compressed track list\n", argv[1]);
		return 1;
	}
	if (tracks->get_track_type() != acl::track_type8::qvvf)
	{
		std::fprintf(stderr, "acl_dump: %s does not hold transform tracks\n", argv[1]);
		return 1;
	}

	const uint32_t num_tracks = tracks->get_num_tracks();
	uint32_t num_samples = tracks->get_num_samples_per_track();
	if (argc == 4)
	{
		char* end = nullptr;
		const unsigned long n = std::strtoul(argv[3], &end, 10);
		if (end == argv[3] || *end != '\0' || n == 0 || n > 100000000UL)
		{
			std::fprintf(stderr, "acl_dump: bad NUM_SAMPLES %s\n", argv[3]);
			return 1;
		}
		num_samples = uint32_t(n);
	}
	const float sample_rate = tracks->get_sample_rate();
	const float duration = tracks->get_finite_duration();

	pose_writer writer(num_tracks);
	std::vector<int32_t> parents(num_tracks, -1);
	for (uint32_t i = 0; i < num_tracks; ++i)
	{
		acl::track_desc_transformf desc;
		if (!tracks->get_track_description(i, desc))
		{
			std::fprintf(stderr, "acl_dump: %s has no track descriptions (write it with acl_compressor -out=)\n", argv[1]);
			return 1;
		}
		writer.defaults[i] = desc.default_value;
		parents[i] = desc.parent_index == acl::k_invalid_track_index ? -1 : int32_t(desc.parent_index);
	}

	acl::scope_disable_fp_exceptions fp_off;
	acl::decompression_context<acl::default_transform_decompression_settings> context;
	if (!context.initialize(*tracks))
	{
		std::fprintf(stderr, "acl_dump: cannot initialize the decompression context\n");
		return 1;
	}

	std::FILE* out = std::fopen(argv[2], "wb");
	if (out == nullptr)
	{
		std::fprintf(stderr, "acl_dump: cannot write %s\n", argv[2]);
		return 1;
	}
	const double rate = sample_rate;
	std::fwrite("ACLDUMP1", 1, 8, out);
	std::fwrite(&num_tracks, sizeof(num_tracks), 1, out);
	std::fwrite(&num_samples, sizeof(num_samples), 1, out);
	std::fwrite(&rate, sizeof(rate), 1, out);
	std::fwrite(parents.data(), sizeof(int32_t), parents.size(), out);

	for (uint32_t sample_index = 0; sample_index < num_samples; ++sample_index)
	{
		const float sample_time = rtm::scalar_min(float(sample_index) / sample_rate, duration);
		context.seek(sample_time, acl::sample_rounding_policy::nearest);
		context.decompress_tracks(writer);
		std::fwrite(writer.values.data(), sizeof(double), writer.values.size(), out);
	}

	const bool ok = std::fflush(out) == 0;
	std::fclose(out);
	allocator.deallocate(buffer, size);
	if (!ok)
	{
		std::fprintf(stderr, "acl_dump: cannot write %s\n", argv[2]);
		return 1;
	}
	return 0;
}
